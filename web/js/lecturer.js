// Lecturer panel: shown on /?lecturer (or once signed in in this tab). The lecturer token is
// asked for once and kept in session storage (this tab only); it then becomes the tab's
// bearer token, so the lecturer operates the rig at any time (the lease panel knows it from
// state.lecturer and sends no heartbeat).
//
// From the queue panel's answers ("queue" on the bus): the waiting list with move up/down and
// remove; skip, extend, pause/resume; maintenance on/off with its message; take the rig
// (POST /api/lease/preempt) and hand it back (POST /api/lease/release); the sessions log
// (GET /api/sessions, and its CSV, fetched with the token: a plain link cannot send it).
//
// Events out: "lecturer" {on} when signing in or out.

import { ApiError } from "./api.js";
import { $, el, setStatus, toast } from "./dom.js";
import { clock, countdown } from "./queue.js";

const TOKEN_KEY = "flexlab.lecturer.token";
const SESSIONS_REFRESH_MS = 500; // at most one sessions fetch per this, however fast slots go

/** Epoch seconds → "HH:MM:SS" on the viewer's clock ("–" for none). */
function timeOfDay(s) {
  if (s === null || s === undefined) return "–";
  return new Date(1000 * s).toLocaleTimeString([], { hour12: false });
}

export class LecturerPanel {
  constructor(ctx) {
    this.ctx = ctx;
    this.q = null;
    this.slotKey = ""; // who holds the rig, in which phase: a change means a session moved
    this.sessionsTimer = null;
    ctx.state.lecturer = false;
    const asked = new URLSearchParams(location.search).has("lecturer");
    $("#lecturer-card").hidden = !(asked || sessionStorage.getItem(TOKEN_KEY));
    $("#lecturer-signin").addEventListener("submit", (e) => {
      e.preventDefault();
      this.signIn($("#lecturer-token").value.trim());
    });
    $("#lecturer-signout").addEventListener("click", () => this.signOut());
    $("#lecturer-preempt").addEventListener("click", () => this.act("/api/lease/preempt", undefined, "You hold the rig"));
    $("#lecturer-release").addEventListener("click", () => this.act("/api/lease/release", undefined, "Handed back to the queue"));
    $("#lecturer-skip").addEventListener("click", () => this.act("/api/queue/skip", undefined, "Turn skipped"));
    $("#lecturer-revoke").addEventListener("click", () => this.revoke());
    $("#lecturer-extend").addEventListener("click", () => this.extend());
    $("#lecturer-pause").addEventListener("click", () => this.act("/api/queue/pause", undefined, "Queue paused"));
    $("#lecturer-resume").addEventListener("click", () => this.act("/api/queue/resume", undefined, "Queue resumed"));
    $("#lecturer-maint-apply").addEventListener("click", () => this.maintenance());
    $("#lecturer-maint-on").addEventListener("change", () => this.maintenance());
    $("#lecturer-maint-message").addEventListener("input", (e) => (e.target.dataset.dirty = "1"));
    $("#sessions-refresh").addEventListener("click", () => this.loadSessions());
    $("#sessions-csv").addEventListener("click", () => this.downloadCsv());
    ctx.bus.on("queue", ({ q, at }) => this.fromQueue(q, at));
  }

  /** A token kept from earlier in this tab: signed in again without asking. */
  async restore() {
    const token = sessionStorage.getItem(TOKEN_KEY);
    if (token) await this.signIn(token, { quiet: true });
  }

  /** Check the token (the queue answers you.role "lecturer" for it), then use it. */
  async signIn(token, { quiet = false } = {}) {
    const { api, state, bus } = this.ctx;
    if (!token) return;
    let ok = false;
    try {
      const res = await fetch("/api/queue", { headers: { Authorization: `Bearer ${token}`, Accept: "application/json" } });
      ok = res.ok && (await res.json())?.you?.role === "lecturer";
    } catch {
      if (!quiet) setStatus("#lecturer-status", "The server did not answer; try again", "error");
      return;
    }
    if (!ok) {
      sessionStorage.removeItem(TOKEN_KEY);
      if (!quiet) setStatus("#lecturer-status", "That is not the lecturer token", "error");
      return;
    }
    sessionStorage.setItem(TOKEN_KEY, token);
    api.setLease(token);
    state.lecturer = true;
    $("#lecturer-token").value = "";
    $("#lecturer-card").hidden = false;
    this.showSignedIn(true);
    setStatus("#lecturer-status", "Signed in as the lecturer: you may operate at any time", "ok");
    bus.emit("lecturer", { on: true });
    await this.loadSessions();
  }

  signOut() {
    const { api, state, bus } = this.ctx;
    sessionStorage.removeItem(TOKEN_KEY);
    api.setLease(null);
    state.lecturer = false;
    this.showSignedIn(false);
    setStatus("#lecturer-status", "Signed out", "ok");
    bus.emit("lecturer", { on: false });
  }

  showSignedIn(on) {
    $("#lecturer-signin").hidden = on;
    $("#lecturer-controls").hidden = !on;
    $("#lecturer-signout").hidden = !on;
    $("#sessions-card").hidden = !on;
    document.body.classList.toggle("lecturer", on);
  }

  // --- from the queue ----------------------------------------------------------------------
  fromQueue(q, at) {
    this.q = q;
    if (!this.ctx.state.lecturer) return;
    const h = q.holder;
    const student = h && h.role === "student";
    const lecturerHolds = h && h.role === "lecturer";
    $("#lecturer-preempt").disabled = Boolean(lecturerHolds);
    $("#lecturer-release").disabled = !lecturerHolds;
    $("#lecturer-skip").disabled = !student;
    $("#lecturer-revoke").disabled = !student;
    $("#lecturer-revoke").title = student
      ? `End ${h.name}'s slot now (the run is stopped, the rig homed); blocked from rejoining for ${clock(q.rejoin_block_s)}`
      : "No student holds the rig";
    $("#lecturer-extend").disabled = !(student && h.phase === "active");
    $("#lecturer-pause").hidden = q.paused;
    $("#lecturer-resume").hidden = !q.paused;
    const on = $("#lecturer-maint-on");
    if (document.activeElement !== on) on.checked = q.maintenance;
    const msg = $("#lecturer-maint-message");
    if (document.activeElement !== msg && !msg.dataset.dirty) msg.value = q.message || "";
    this.renderQueue(q, at);
    // A slot opened, started or ended: the log has a new row or a new end.
    const key = h ? `${h.name}|${h.phase}|${h.since}` : `-|${q.handover ? "handover" : ""}`;
    if (key !== this.slotKey) {
      this.slotKey = key;
      this.scheduleSessions();
    }
  }

  renderQueue(q, at) {
    const n = q.waiting.length;
    const frozen = q.paused || !q.holder || q.holder.phase !== "active" || q.holder.role === "lecturer";
    const button = (label, title, fn, disabled = false) => {
      const b = el("button", { className: "small", type: "button", title, "aria-label": title, disabled }, label);
      b.addEventListener("click", fn);
      return b;
    };
    $("#lecturer-queue").replaceChildren(
      ...q.waiting.map((w) =>
        el(
          "li",
          { dataset: { name: w.name, position: String(w.position) } },
          el("span", { className: "q-pos" }, `${w.position}.`),
          el("span", { className: "q-name", title: w.name }, w.name),
          el("span", { className: "q-eta" }, countdown(w.eta_s, at, { frozen })),
          el(
            "span",
            { className: "q-actions" },
            button("▲", `Move ${w.name} up`, () => this.move(w.name, w.position - 1), w.position <= 1),
            button("▼", `Move ${w.name} down`, () => this.move(w.name, w.position + 1), w.position >= n),
            button("✕", `Remove ${w.name} (blocked from rejoining for ${clock(q.rejoin_block_s)})`, () => this.remove(w.name)),
          ),
        ),
      ),
    );
    $("#lecturer-queue-empty").hidden = n > 0;
  }

  // --- actions -----------------------------------------------------------------------------
  async act(path, body, done, method = "post") {
    const { api, bus } = this.ctx;
    try {
      await api[method](path, body);
      setStatus("#lecturer-status", done, "ok");
    } catch (err) {
      const msg = err instanceof ApiError ? err.message : String(err);
      setStatus("#lecturer-status", msg, "error");
      toast(msg);
    }
    bus.emit("queue-poll");
    this.scheduleSessions();
  }

  move(name, position) {
    return this.act("/api/queue/move", { name, position }, `${name} moved to #${position}`);
  }

  remove(name) {
    return this.act("/api/queue/remove", { name }, `${name} removed from the queue`);
  }

  /** The holder off the rig (POST /api/queue/remove on the holder: the slot ends "revoked"). */
  revoke() {
    const h = this.q && this.q.holder;
    if (!h || h.role !== "student") return;
    return this.act("/api/queue/remove", { name: h.name }, `${h.name}'s slot revoked`);
  }

  extend() {
    const seconds = Number($("#lecturer-extend-s").value);
    if (!(seconds > 0 && seconds <= 3600)) {
      setStatus("#lecturer-status", "Extend by 1 to 3600 s", "error");
      return;
    }
    return this.act("/api/queue/extend", { seconds }, `Slot extended by ${clock(seconds)}`);
  }

  async maintenance() {
    const on = $("#lecturer-maint-on").checked;
    const msg = $("#lecturer-maint-message");
    await this.act("/api/maintenance", { on, message: msg.value.trim() }, on ? "Maintenance on: the queue is closed" : "Maintenance off: the queue is open", "put");
    delete msg.dataset.dirty;
  }

  // --- the sessions log ----------------------------------------------------------------------
  scheduleSessions() {
    if (!this.ctx.state.lecturer || this.sessionsTimer) return;
    this.sessionsTimer = setTimeout(() => {
      this.sessionsTimer = null;
      this.loadSessions();
    }, SESSIONS_REFRESH_MS);
  }

  async loadSessions() {
    const { api } = this.ctx;
    if (!this.ctx.state.lecturer) return;
    let rows;
    try {
      rows = await api.get("/api/sessions");
    } catch (err) {
      $("#sessions-status").textContent = err instanceof ApiError ? err.message : String(err);
      return;
    }
    // Newest first: the lecturer looks at what just happened.
    $("#sessions-body").replaceChildren(...rows.slice().reverse().map((r) => this.sessionRow(r)));
    $("#sessions-status").textContent = `${rows.length} slot${rows.length === 1 ? "" : "s"}`;
  }

  sessionRow(r) {
    const held = r.confirmed && r.to !== null ? clock(r.to - r.from) : r.confirmed ? "now" : "–";
    const ended = r.ended ? el("span", { title: r.detail || "" }, r.ended) : el("b", {}, "in progress");
    const runs = r.runs.map((x) => `#${x.id}`).join(" ") || "–";
    return el(
      "tr",
      { dataset: { id: String(r.id), name: r.name, ended: r.ended || "" } },
      el("td", { className: "num" }, String(r.id)),
      el("td", {}, r.name, r.role === "lecturer" ? " (lecturer)" : ""),
      el("td", { className: "num" }, timeOfDay(r.offered_at)),
      el("td", { className: "num" }, r.confirmed ? timeOfDay(r.from) : "–"),
      el("td", { className: "num" }, timeOfDay(r.to)),
      el("td", { className: "num" }, held),
      el("td", {}, ended),
      el("td", { className: "runs-ids" }, runs),
    );
  }

  async downloadCsv() {
    const { api } = this.ctx;
    try {
      const text = await api.get("/api/sessions.csv");
      const url = URL.createObjectURL(new Blob([text], { type: "text/csv" }));
      const day = new Date().toISOString().slice(0, 10);
      const a = el("a", { href: url, download: `sessions-${day}.csv` });
      document.body.append(a);
      a.click();
      a.remove();
      setTimeout(() => URL.revokeObjectURL(url), 10_000);
    } catch (err) {
      toast(err instanceof ApiError ? err.message : String(err));
    }
  }
}
