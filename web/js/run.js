// Run panel: Run, Stop, Reset, Home and Reset rig; the mode banner; E-STOP (anyone, no lease).
//
// Which buttons are enabled follows the lease and the mode: Run only from IDLE, Stop while
// RUNNING, Reset after a FAULT or an E-STOP. Home and Reset rig appear when the server offers
// them (POST /api/home, POST /api/reset {"rig": true}: read from its OpenAPI document).

import { $, toast } from "./dom.js";

const ESTOP_HOLD_MS = 1500; // the banner keeps showing a local E-STOP over older stream samples
const ESTOP_DIRECT_TIMEOUT_MS = 2000; // the rig core answers within 0.5 s (or kills the loop)

/**
 * Press the rig core's own E-STOP listener (GET /api/health names it: estop.http). It bypasses
 * the web server, so a busy or frozen server cannot delay it. A "simple" cross-origin POST (no
 * body, no custom header): no preflight, and the listener allows any origin.
 */
export async function pressDirect(url) {
  const ctl = new AbortController();
  const timer = setTimeout(() => ctl.abort(), ESTOP_DIRECT_TIMEOUT_MS);
  try {
    const res = await fetch(url, { method: "POST", mode: "cors", cache: "no-store", keepalive: true, signal: ctl.signal });
    if (!res.ok) throw new Error(`HTTP ${res.status}`);
    return await res.json();
  } finally {
    clearTimeout(timer);
  }
}

export class RunPanel {
  constructor(ctx, { beforeRun }) {
    this.ctx = ctx;
    this.beforeRun = beforeRun; // async () => bool: the reference was applied
    this.estopShownUntil = 0;
    this.estopUrl = null; // the rig core's own E-STOP URL, from /api/health
    this.learnEstopUrl();
    $("#run").addEventListener("click", () => this.run());
    $("#stop").addEventListener("click", () => this.command("/api/stop"));
    $("#reset").addEventListener("click", () => this.command("/api/reset"));
    $("#home").addEventListener("click", () => this.command("/api/home"));
    $("#reset-rig").addEventListener("click", () => this.command("/api/reset", { rig: true }));
    $("#estop").addEventListener("click", () => this.estop());
    ctx.bus.on("lease", () => this.updateButtons());
    ctx.bus.on("stream-mode", ({ mode }) => {
      if (mode !== ctx.state.mode && !this.holdingEstop()) {
        this.setMode(mode, "");
        ctx.bus.emit("poll");
      }
    });
    ctx.bus.on("state", (s) => this.fromState(s));
  }

  async learnEstopUrl() {
    try {
      const health = await this.ctx.api.get("/api/health", { auth: false, timeoutMs: 5000 });
      this.estopUrl = health?.estop?.http || null;
    } catch {
      this.estopUrl = null; // the API path still works; asked again after the next press
    }
    document.body.dataset.estopPath = this.estopUrl ? "direct" : "api"; // for tests and support
  }

  holdingEstop() {
    return this.ctx.state.mode === "ESTOP" && performance.now() < this.estopShownUntil;
  }

  /** The polled state: its mode counts only while the stream (which is faster) is down. */
  fromState(s) {
    if (!this.ctx.streamConnected() && !this.holdingEstop()) this.setMode(s.mode, s.reason);
    else if (s.mode === this.ctx.state.mode) this.setMode(s.mode, s.reason);
  }

  setMode(mode, reason) {
    const { state, bus } = this.ctx;
    if (mode === state.mode && reason === state.reason) return;
    const was = state.mode;
    state.mode = mode;
    state.reason = reason || "";
    $("#mode-banner").className = `mode mode-${mode.toLowerCase()}`;
    $("#mode-text").textContent = mode;
    $("#mode-reason").textContent = state.reason;
    document.body.dataset.mode = mode;
    this.updateButtons();
    if (was !== mode) bus.emit("mode", { mode, was, reason: state.reason });
  }

  updateButtons() {
    const { mine } = this.ctx.state.lease;
    const { mode, capabilities } = this.ctx.state;
    const halted = mode === "FAULT" || mode === "ESTOP";
    $("#run").disabled = !mine || mode !== "IDLE";
    $("#run").title = mode === "IDLE" ? "" : halted ? "Reset first" : "A run is going on";
    $("#run-duration").disabled = !mine;
    $("#stop").disabled = !mine || mode !== "RUNNING";
    $("#reset").disabled = !mine || !halted;
    $("#home").hidden = !capabilities.home;
    $("#home").disabled = !mine || mode !== "IDLE";
    $("#reset-rig").hidden = !capabilities.resetRig || !halted;
    $("#reset-rig").disabled = !mine;
  }

  async run() {
    const { api, explain } = this.ctx;
    if (!(await this.beforeRun())) return;
    const dur = $("#run-duration").value.trim();
    try {
      // The banner follows the stream: its samples say RUNNING once the loop has started.
      await api.post("/api/run", dur ? { duration_s: Number(dur) } : {});
    } catch (err) {
      toast(explain(err));
    }
  }

  async command(path, body) {
    const { api, explain, bus } = this.ctx;
    try {
      const res = await api.post(path, body);
      if (res && typeof res.mode === "string") this.setMode(res.mode, res.reason ?? "");
      bus.emit("poll");
    } catch (err) {
      toast(explain(err));
    }
  }

  async estop() {
    // Anyone may stop the rig: no lease needed, and it goes out before anything else.
    // Two paths at once: the rig core's own listener first (it never waits on the web
    // server), and the API as well (it also works where the listener cannot be reached).
    const { api, explain, bus } = this.ctx;
    const direct = this.estopUrl ? pressDirect(this.estopUrl) : Promise.reject(new Error("no direct path"));
    const sent = api.post("/api/estop", undefined, { auth: Boolean(api.token), timeoutMs: 3000 });
    this.estopShownUntil = performance.now() + ESTOP_HOLD_MS;
    this.setMode("ESTOP", "e-stop pressed here");
    const [viaRig, viaApi] = await Promise.allSettled([direct, sent]);
    if (viaRig.status === "rejected" && viaApi.status === "rejected") {
      toast(`E-STOP not confirmed by the server: ${explain(viaApi.reason)}`);
    }
    if (viaRig.status === "rejected") this.learnEstopUrl();
    bus.emit("poll");
  }
}
