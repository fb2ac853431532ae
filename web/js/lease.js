// Lease panel (top bar): who operates the rig, the one way in (Claim control / Join the queue),
// Release, and the heartbeat that keeps the slot.
//
// The operator lease is the class queue's slot, so the panel follows the queue panel's
// answers ("queue" on the bus, GET /api/queue): whether *we* operate is the queue's "you"
// (operator, phase active) for our token, never a guess from names. One button, two ways in:
// on a free rig nobody waits for it is "Claim control" (POST /api/lease, as before the queue:
// the rig at once); otherwise "Join the queue" (POST /api/queue; the queue panel then shows
// the place, the prompt and the countdowns). A claim that loses a race (409: someone came
// first) joins the queue instead. The queue token is the operator token when the turn comes,
// so it is kept where the lease token always was (api.setLease). A token the queue no longer
// knows (the slot ended, the place was removed) is dropped here and only here.
//
// The lecturer (lecturer panel, ?lecturer) operates at any time with the lecturer token:
// no claim, no heartbeat (the lecturer's hold has no clock), and the token is never dropped.

import { ApiError } from "./api.js";
import { $, el, toast } from "./dom.js";
import { clock, countdown, roleOf } from "./queue.js";

// The heartbeat comes three times per lease lifetime (ttl_s from the server), so one late
// timer on a busy computer does not lose the slot.
const beatMs = (ttlS) => Math.max(1000, (1000 * ttlS) / 3);

export class LeasePanel {
  constructor(ctx) {
    this.ctx = ctx;
    this.heartbeatTimer = null;
    this.ttlS = 10;
    this.initialised = false;
    this.q = null;
    this.at = 0;
    $("#lease-name").value = ctx.api.name;
    $("#lease-claim").addEventListener("click", () => this.claim());
    $("#lease-name").addEventListener("keydown", (e) => e.key === "Enter" && this.claim());
    $("#lease-code").addEventListener("keydown", (e) => e.key === "Enter" && this.claim());
    $("#lease-release").addEventListener("click", () => this.release());
    // A 401/403 from any call, or a 409 naming a holder: ask the queue where we stand (a
    // refused call does not mean our place is gone: a preempted student keeps it).
    ctx.bus.on("lease-lost", () => this.refresh());
    ctx.bus.on("lease-check", () => this.refresh());
    ctx.bus.on("queue", ({ q, at }) => this.fromQueue(q, at));
    ctx.bus.on("lecturer", () => this.q && this.fromQueue(this.q, this.at));
    ctx.bus.on("state", (s) => {
      const holder = s.lease ? s.lease.holder : null; // StateOut.lease: null or {holder, ...}
      if (holder !== ctx.state.lease.holder) this.refresh();
    });
  }

  /** Ask the queue now (its answer comes back as "queue"). */
  refresh() {
    this.ctx.bus.emit("queue-poll");
  }

  fromQueue(q, at) {
    const { api, state } = this.ctx;
    this.q = q;
    this.at = at;
    this.ttlS = q.lease_ttl_s;
    const holder = q.holder ? q.holder.name : null;
    const role = roleOf(q, state.lecturer);
    if (role === "lecturer") return this.show(holder, true);
    // Asked with our token (the queue panel drops other answers): the queue does not know it.
    if (api.token && role === "observer") api.setLease(null);
    this.show(holder, role === "operator");
  }

  show(holder, mine) {
    const { state, bus } = this.ctx;
    const changed = state.lease.holder !== holder || state.lease.mine !== mine;
    const gained = mine && !state.lease.mine;
    state.lease = { holder, mine };
    document.body.classList.toggle("operator", mine);
    document.body.classList.toggle("viewer", !mine);
    document.body.dataset.lease = mine ? "mine" : holder ? "other" : "free";
    this.render(holder, mine);
    const beat = mine && !state.lecturer;
    if (beat && !this.heartbeatTimer) this.heartbeatTimer = setInterval(() => this.heartbeat(), beatMs(this.ttlS));
    if (!beat && this.heartbeatTimer) {
      clearInterval(this.heartbeatTimer);
      this.heartbeatTimer = null;
    }
    if (!changed && this.initialised) return;
    this.initialised = true;
    bus.emit("lease", { holder, mine });
    if (gained && this.q) bus.emit("lease-claimed"); // the controls reload what is live
  }

  /** The status line, and which of name / code / claim / release shows. */
  render(holder, mine) {
    const { state } = this.ctx;
    const q = this.q;
    const role = q ? roleOf(q, state.lecturer) : mine ? "operator" : "observer";
    const who = el("b", {}, holder || "");
    const status = $("#lease-status");
    const h = q && q.holder;
    const left = () =>
      h && h.phase === "active" && h.time_left_s !== null
        ? [" · ", countdown(h.time_left_s, this.at, { frozen: q.paused }), " left"]
        : [];
    if (role === "lecturer") {
      if (holder === "lecturer") status.replaceChildren("You hold the rig (lecturer)");
      else if (holder) status.replaceChildren("Lecturer · ", who, " operates", ...left(), " · you may operate too");
      else status.replaceChildren("Lecturer · the rig is free · you may operate");
    } else if (mine) {
      status.replaceChildren("You operate the rig as ", who, ...left());
    } else if (role === "offered") {
      status.replaceChildren(el("b", {}, "Your turn: confirm it"));
    } else if (role === "waiting") {
      status.replaceChildren(`You are #${q.you.position} in the queue as `, el("b", {}, q.you.name));
    } else if (holder) {
      status.replaceChildren("Operated by ", who, ...left(), " — you are watching");
    } else if (q && q.waiting.length) {
      status.replaceChildren("Nobody operates the rig — handing over to ", el("b", {}, q.waiting[0].name));
    } else {
      status.replaceChildren("Nobody operates the rig — claim control to operate");
    }
    const direct = !q || (!q.holder && q.waiting.length === 0 && !q.maintenance);
    const joinable = role === "observer";
    const claim = $("#lease-claim");
    claim.hidden = !joinable;
    claim.textContent = direct ? "Claim control" : "Join the queue";
    claim.disabled = Boolean(q && q.maintenance);
    claim.title = q && q.maintenance ? `Closed for maintenance${q.message ? `: ${q.message}` : ""}` : "";
    $("#lease-name").hidden = !joinable;
    $("#lease-code").hidden = !joinable || !(q && q.class_code_required);
    $("#lease-release").hidden = !(mine && role !== "lecturer");
    const note = $("#readonly-note");
    note.hidden = mine;
    note.textContent =
      role === "waiting" || role === "offered"
        ? "You are in the queue: the controls open when your turn comes and you confirm it. Anyone may press E-STOP."
        : direct
          ? "You are watching. Claim control (top right) to change the controller, the reference or to run. Anyone may press E-STOP."
          : "You are watching. Join the queue (top right) to operate the rig in your turn. Anyone may press E-STOP.";
  }

  async claim() {
    const { api, explain, bus } = this.ctx;
    const name = $("#lease-name").value.trim();
    if (!name) {
      toast("Type your name first, so others see who operates the rig");
      $("#lease-name").focus();
      return;
    }
    const q = this.q;
    const body = { name };
    const code = $("#lease-code").value.trim();
    if (q && q.class_code_required) {
      if (!code) {
        toast("Type the class code your lecturer gave you");
        $("#lease-code").focus();
        return;
      }
      body.code = code;
    }
    bus.emit("queue-unlock-audio"); // a user gesture: the "your turn" beep may play later
    const opts = { auth: Boolean(api.token) };
    try {
      if (!q || (!q.holder && q.waiting.length === 0 && !q.maintenance)) {
        try {
          const res = await api.post("/api/lease", body, opts);
          api.setLease(res.token, name);
          this.ttlS = res.ttl_s;
          this.show(res.holder, true);
          toast(`You now operate the rig, ${name}`, "ok");
          this.refresh();
          return;
        } catch (err) {
          // Someone came first (or people wait): take a place in the queue instead.
          if (!(err instanceof ApiError) || err.status !== 409 || err.field === "name") throw err;
        }
      }
      const res = await api.post("/api/queue", body, opts);
      api.setLease(res.token, res.name);
      if (res.phase === "waiting") toast(`You are #${res.position} in the queue, ${res.name}: about ${clock(res.eta_s)} to wait`, "ok");
    } catch (err) {
      toast(explain(err));
    }
    this.refresh();
  }

  async release() {
    const { api, explain, bus } = this.ctx;
    bus.emit("queue-leaving");
    // No heartbeat may leave after the release: it would be refused (403) once the rig is
    // handed back. A failed release restarts it with the queue's next answer.
    if (this.heartbeatTimer) {
      clearInterval(this.heartbeatTimer);
      this.heartbeatTimer = null;
    }
    try {
      await api.delete("/api/lease");
    } catch (err) {
      if (!(err instanceof ApiError) || ![401, 403, 404].includes(err.status)) {
        toast(explain(err));
        return;
      }
    }
    api.setLease(null);
    this.show(null, false);
    this.refresh();
  }

  async heartbeat() {
    const { api } = this.ctx;
    if (!api.token || this.ctx.state.lecturer) return;
    try {
      await api.post("/api/lease/heartbeat");
    } catch (err) {
      // Lost, preempted or ended: the queue's answer says which (and keeps a place we still have).
      if (err instanceof ApiError && [401, 403, 409].includes(err.status)) this.refresh();
    }
  }
}
