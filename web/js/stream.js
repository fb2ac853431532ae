// The live sample stream (WS /api/stream): frames {seq, first_sample, fields, samples}.
// Reconnects with back-off; counts frames, samples and gaps (a jump in seq is a lost frame).

import { RateWindow } from "./rate.js";

export class LiveStream {
  constructor(url, { onFrame, onStatus } = {}) {
    this.url = url;
    this.onFrame = onFrame || (() => {});
    this.onStatus = onStatus || (() => {});
    this.ws = null;
    this.stats = { frames: 0, samples: 0, lostFrames: 0, connected: false, fps: 0, lastSeq: null };
    this._frameRate = new RateWindow();
    this._retry = 250;
    this._closed = false;
  }

  start() {
    this._closed = false;
    this._connect();
  }

  stop() {
    this._closed = true;
    if (this.ws) this.ws.close();
  }

  _connect() {
    let ws;
    try {
      ws = new WebSocket(this.url);
    } catch {
      this._schedule();
      return;
    }
    this.ws = ws;
    ws.onopen = () => {
      this._retry = 250;
      this.stats.connected = true;
      this.stats.lastSeq = null;
      this.onStatus(true);
    };
    ws.onmessage = (ev) => {
      let frame;
      try {
        frame = JSON.parse(ev.data);
      } catch {
        return;
      }
      if (!frame || !Array.isArray(frame.samples)) return;
      if (this.stats.lastSeq !== null && frame.seq > this.stats.lastSeq + 1) {
        this.stats.lostFrames += frame.seq - this.stats.lastSeq - 1;
      }
      this.stats.lastSeq = frame.seq;
      this.stats.frames += 1;
      this.stats.samples += frame.samples.length;
      this.stats.fps = this._frameRate.tick(performance.now());
      this.onFrame(frame);
    };
    ws.onclose = () => {
      if (this.ws !== ws) return;
      this.stats.connected = false;
      this.onStatus(false);
      this._schedule();
    };
    ws.onerror = () => {
      // onclose follows; nothing to do here (and nothing to log: a restart is routine).
    };
  }

  _schedule() {
    if (this._closed) return;
    setTimeout(() => this._connect(), this._retry);
    this._retry = Math.min(4000, this._retry * 2);
  }
}
