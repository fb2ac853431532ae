// The live sample stream: frames {seq, first_sample, fields, samples}, from the rig's NATS bus
// (bus.js) when the server has one, else (or with ?live=stream) from WS /api/stream.
// Reconnects with back-off; counts frames, samples and gaps (a jump in seq is a lost frame).
// Over the bus the state, events and scene pose come too: announced as window events
// "flexlab-bus" {stream, message} (main.js hands them to the panels).

import { BusClient, busInfo } from "./bus.js";
import { RateWindow } from "./rate.js";

export class LiveStream {
  constructor(url, { onFrame, onStatus } = {}) {
    this.url = url;
    this.onFrame = onFrame || (() => {});
    this.onStatus = onStatus || (() => {});
    this.ws = null;
    this.stats = { frames: 0, samples: 0, lostFrames: 0, connected: false, fps: 0, lastSeq: null, via: null, malformed: 0 };
    this.bus = null;
    this._frameRate = new RateWindow();
    this._retry = 250;
    this._closed = false;
  }

  start() {
    this._closed = false;
    const wanted = new URLSearchParams(location.search).get("live");
    if (wanted === "stream") this._connect();
    else this._startBus();
  }

  stop() {
    this._closed = true;
    if (this.ws) this.ws.close();
    if (this.bus) this.bus.stop();
  }

  async _startBus() {
    const announce = (stream) => (message) =>
      window.dispatchEvent(new CustomEvent("flexlab-bus", { detail: { stream, message } }));
    try {
      const info = await busInfo();
      if (!info) throw new Error("no bus");
      const bus = new BusClient(info, {
        onFrame: (frame) => this._frame(frame),
        onMalformed: (n) => (this.stats.malformed = n),
        onState: announce("state"),
        onEvent: announce("events"),
        onScene: announce("scene"),
        onStatus: (connected) => {
          this.stats.connected = connected;
          this.onStatus(connected);
        },
      });
      this.bus = bus;
      this.stats.via = "bus";
      await bus.start();
    } catch {
      // No bus, no client module, or nats-server unreachable: the server's own stream.
      if (this.bus) this.bus.stop().catch(() => {});
      this.bus = null;
      this._connect();
    }
  }

  _frame(frame) {
    if (!frame || !Array.isArray(frame.samples)) return;
    if (this.stats.lastSeq !== null && frame.seq > this.stats.lastSeq + 1) {
      this.stats.lostFrames += frame.seq - this.stats.lastSeq - 1;
    }
    this.stats.lastSeq = frame.seq;
    this.stats.frames += 1;
    this.stats.samples += frame.samples.length;
    this.stats.fps = this._frameRate.tick(performance.now());
    this.onFrame(frame);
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
    this.stats.via = "stream";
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
      this._frame(frame);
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
