// The live data over the rig's NATS bus: GET /api/bus says where nats-server's websocket is
// and gives subscribe-only credentials; the official client (npm nats.ws, served from
// web/node_modules as a plain ES module) follows flexlab.<rig>.samples|state|events|scene.
// The first state and the recent events come from the snapshot request (a late joiner sees
// the rig at once); after a reconnect it is asked again. A message that is not its subject's
// shape is refused and counted (stats.malformed); frames lost show as jumps of their seq.

const CLIENT = "/node_modules/nats.ws/esm/nats.js";

/** Where the bus is (GET /api/bus), or null when this server has none. */
export async function busInfo() {
  const res = await fetch("/api/bus", { cache: "no-store" });
  if (!res.ok) return null;
  const info = await res.json();
  return info && info.ws_url && info.viewer ? info : null;
}

const isNum = (v) => typeof v === "number";
const isSeq = (m) => Number.isInteger(m.seq) && m.seq >= 0;

/** The message if it has its subject's shape, else null (see server/bus/messages.py). */
export function checkMessage(stream, m) {
  if (!m || typeof m !== "object" || Array.isArray(m) || !isSeq(m)) return null;
  if (stream === "samples") {
    const ok = Array.isArray(m.fields) && Array.isArray(m.samples) && m.samples.length > 0
      && m.samples.every((r) => Array.isArray(r) && r.length === m.fields.length && r.every((v) => v === null || isNum(v)));
    return ok ? m : null;
  }
  if (stream === "state") return typeof m.mode === "string" ? m : null;
  if (stream === "events") return typeof m.kind === "string" ? m : null;
  if (stream === "scene") return isNum(m.theta) && isNum(m.theta_ref) && Array.isArray(m.q) ? m : null;
  return null;
}

export class BusClient {
  /** handlers: onFrame(frame), onState(state), onEvent(event), onScene(pose), onStatus(connected),
   * onMalformed(count) */
  constructor(info, handlers = {}) {
    this.info = info;
    this.h = handlers;
    this.nc = null;
    this.malformed = 0;
    this.reconnects = 0;
    this.connected = false;
    this._closed = false;
  }

  async start() {
    const nats = await import(CLIENT);
    const { info } = this;
    this.nc = await nats.connect({
      servers: info.ws_url,
      user: info.viewer.user,
      pass: info.viewer.password,
      name: "flexlab-console",
      maxReconnectAttempts: -1,
      reconnectTimeWait: 500,
      pingInterval: 5000,
    });
    this._setConnected(true);
    const streams = { samples: this.h.onFrame, state: this.h.onState, events: this.h.onEvent, scene: this.h.onScene };
    for (const [stream, handler] of Object.entries(streams)) {
      this.nc.subscribe(info.subjects[stream], {
        callback: (err, msg) => {
          if (err) return;
          let m = null;
          try {
            m = checkMessage(stream, msg.json());
          } catch {
            m = null;
          }
          if (m === null) {
            this.malformed += 1;
            if (this.h.onMalformed) this.h.onMalformed(this.malformed);
            return;
          }
          if (handler) handler(m);
        },
      });
    }
    this._watch();
    await this.askSnapshot();
  }

  async askSnapshot() {
    try {
      const reply = await this.nc.request(this.info.subjects.snapshot, undefined, { timeout: 3000 });
      const snap = reply.json();
      if (snap.state && this.h.onState) this.h.onState(snap.state);
      if (this.h.onEvent) for (const e of snap.events || []) this.h.onEvent(e, { old: true });
      if (snap.scene && this.h.onScene) this.h.onScene(snap.scene);
    } catch {
      // the rig answers when it is back; the streams carry the state meanwhile
    }
  }

  async _watch() {
    for await (const s of this.nc.status()) {
      if (s.type === "disconnect" || s.type === "reconnecting") this._setConnected(false);
      else if (s.type === "reconnect") {
        this.reconnects += 1;
        this._setConnected(true);
        this.askSnapshot();
      }
    }
  }

  _setConnected(connected) {
    if (connected === this.connected) return;
    this.connected = connected;
    if (this.h.onStatus) this.h.onStatus(connected);
  }

  async stop() {
    this._closed = true;
    if (this.nc) await this.nc.close();
  }
}
