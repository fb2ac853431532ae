// The server's state, polled (GET /api/state: StateOut) and announced as "state" on the bus;
// the "server ok / unreachable" indicator. Any panel may ask for a poll now ("poll").

import { $ } from "./dom.js";

const POLL_MS = 1000;

export class StatePoller {
  constructor(ctx) {
    this.ctx = ctx;
    this.inflight = null;
    ctx.bus.on("poll", () => this.poll());
  }

  start() {
    setInterval(() => this.poll(), POLL_MS);
    return this.poll();
  }

  poll() {
    // One request at a time: a burst of asks is answered by the request under way.
    if (!this.inflight) this.inflight = this._poll().finally(() => (this.inflight = null));
    return this.inflight;
  }

  async _poll() {
    const conn = $("#conn");
    try {
      const s = await this.ctx.api.get("/api/state", { auth: false });
      conn.textContent = "server ok";
      conn.className = "conn ok";
      this.ctx.bus.emit("state", s);
    } catch {
      conn.textContent = "server unreachable";
      conn.className = "conn bad";
    }
  }
}
