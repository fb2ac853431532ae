// Class queue panel: who operates and for how long, who waits (position, ETA), the queue's
// paused / maintenance state with the lecturer's message — for everyone. For a student with a
// place: the "Your turn: confirm" prompt (with its deadline, a title flash and a short beep),
// the warning at 60 s left in the slot, and, when the slot ends, why.
//
// GET /api/queue answers QueueOut (see GET /openapi.json). It is asked as a long poll,
// ?since=<version>&wait_s=2: the server answers at once when the queue changed, else after
// 2 s, so a change shows within a round trip and an idle page asks every ~2 s. With our token
// its "you" says where this tab stands: operator (phase offered or active), waiting (position,
// eta_s), observer, or lecturer. Each answer is announced on the bus as "queue" {q, at}
// (at: performance.now() when it arrived; countdowns run locally from there). An answer
// fetched with another token than the tab's current one is dropped (the lease panel owns the
// token and drops a token the queue no longer knows).
//
// Events in: "queue-poll" (ask now), "queue-leaving" (this tab gives its place up: no
// "why" notice), "queue-unlock-audio" (a user gesture: the beep may play later).

import { ApiError } from "./api.js";
import { $, el, toast } from "./dom.js";

const WAIT_S = 2; // [s] long-poll bound: the idle polling period
const RETRY_MS = 2000; // after a failed poll
const TICK_MS = 250; // countdowns
const WARN_S = 60; // [s] the slot warning
const TITLE = document.title;
const FLASH_TITLE = "▶ Your turn: confirm!";
const FLASH_MS = 700;

/** [s] → "m:ss" ("h:mm:ss" past an hour); "–" for an unknown or endless time. */
export function clock(s) {
  if (s === null || s === undefined || !Number.isFinite(s)) return "–";
  const t = Math.max(0, Math.ceil(s - 1e-6));
  const h = Math.floor(t / 3600);
  const m = Math.floor((t % 3600) / 60);
  const sec = String(t % 60).padStart(2, "0");
  return h ? `${h}:${String(m).padStart(2, "0")}:${sec}` : `${m}:${sec}`;
}

/** A countdown span: counts down from leftS [s] (as of `at`, performance.now() ms) unless frozen. */
export function countdown(leftS, at, { frozen = false, className = "countdown" } = {}) {
  const span = el("span", { className }, clock(leftS));
  if (!frozen && Number.isFinite(leftS)) span.dataset.deadline = String(at + 1000 * leftS);
  return span;
}

/** Every live countdown on the page, brought to now. */
function tickCountdowns(now) {
  for (const span of document.querySelectorAll("[data-deadline]")) {
    span.textContent = clock((Number(span.dataset.deadline) - now) / 1000);
  }
}

/** Where this tab stands in the queue: observer, waiting, offered, operator or lecturer. */
export function roleOf(q, lecturer) {
  if (lecturer) return "lecturer";
  const you = q && q.you;
  if (!you) return "observer";
  if (you.role === "operator") return you.phase === "active" ? "operator" : "offered";
  if (you.role === "waiting") return "waiting";
  return "observer";
}

export class QueuePanel {
  constructor(ctx) {
    this.ctx = ctx;
    this.q = null;
    this.at = 0; // performance.now() when this.q arrived
    this.role = "observer";
    this.slotDeadline = null; // [ms, performance.now()] end of our slot while we operate
    this.confirmDeadline = null; // [ms] end of our confirm window while we are offered
    this.lastSlotDeadline = null; // the same, as of the answer before
    this.lastConfirmDeadline = null;
    this.leaving = false;
    this.flashTimer = null;
    this.audio = null;
    this.beeps = 0; // beeps played (for the tests)
    this.started = false;
    ctx.state.queue = null;
    $("#queue-confirm").addEventListener("click", () => this.confirm());
    $("#queue-prompt-leave").addEventListener("click", () => this.leave());
    $("#queue-leave").addEventListener("click", () => this.leave());
    $("#queue-notice-close").addEventListener("click", () => this.notice(null));
    ctx.bus.on("queue-poll", () => this.pollNow());
    ctx.bus.on("queue-leaving", () => (this.leaving = true));
    ctx.bus.on("queue-unlock-audio", () => this.unlockAudio());
    ctx.bus.on("lecturer", () => this.pollNow());
    setInterval(() => this.tick(), TICK_MS);
  }

  /** The first answer (awaited), then the long poll for good. */
  async start() {
    await this.pollNow();
    if (!this.started) {
      this.started = true;
      this.longPoll();
    }
  }

  async fetch(qs) {
    const { api } = this.ctx;
    const token = api.token;
    const q = await api.get(`/api/queue${qs}`, { auth: Boolean(token), timeoutMs: 1000 * (WAIT_S + 8) });
    // Asked with a token the tab no longer has (it joined, left or signed in meanwhile).
    if (token !== api.token) return false;
    // An older answer than the one shown (a long poll and an immediate poll crossed).
    if (this.q && q.now < this.q.now) return false;
    this.accept(q, performance.now());
    return true;
  }

  async pollNow() {
    try {
      await this.fetch("");
    } catch {
      /* the long poll retries; the state poller shows "server unreachable" */
    }
  }

  async longPoll() {
    for (;;) {
      try {
        const since = this.q ? `?since=${this.q.version}&wait_s=${WAIT_S}` : "";
        await this.fetch(since);
      } catch {
        await new Promise((r) => setTimeout(r, RETRY_MS));
      }
    }
  }

  accept(q, at) {
    const { state, bus } = this.ctx;
    this.q = q;
    this.at = at;
    state.queue = q;
    const role = roleOf(q, state.lecturer);
    const holder = q.holder;
    const counting = (h) => h && !q.paused && h.phase === "active" && h.time_left_s !== null;
    // The deadlines as of the previous answer: a slot lost at its deadline ran out of time.
    this.lastSlotDeadline = this.slotDeadline;
    this.lastConfirmDeadline = this.confirmDeadline;
    this.slotDeadline = role === "operator" && counting(holder) ? at + 1000 * holder.time_left_s : null;
    this.confirmDeadline =
      role === "offered" && holder && holder.confirm_left_s !== null && !q.paused ? at + 1000 * holder.confirm_left_s : null;
    this.follow(role);
    this.render();
    bus.emit("queue", { q, at });
  }

  /** What changed for this tab: the prompt, and the notice saying why a slot or place ended. */
  follow(role) {
    const was = this.role;
    const q = this.q;
    document.body.dataset.queue = role;
    if (role === was) return;
    this.role = role;
    const leaving = this.leaving;
    this.leaving = false;
    if (role === "offered") {
      this.notice(null);
      this.startFlash();
      this.beep();
    } else {
      this.stopFlash();
    }
    if (role === "operator") {
      // The previous slot's end could not home the rig (a FAULT or an E-STOP): say so.
      const after = q.rig_after_slot;
      if (was !== "operator" && after && !after.homed && after.mode && after.mode !== "IDLE" && after.mode !== "RUNNING") {
        this.notice(`The rig is in ${after.mode}${after.mode_reason ? ` (${after.mode_reason})` : ""}: it could not be homed after the last slot. Press Reset rig before your first run.`, "rig-fault");
      } else {
        this.notice(null);
      }
    }
    if (leaving || role === "lecturer" || was === "lecturer") return;
    const lecturerHolds = q.holder && q.holder.role === "lecturer";
    const late = (deadline) => deadline !== null && performance.now() > deadline - 1500;
    if (was === "operator") {
      if (role === "waiting" && q.maintenance) {
        this.notice(
          `The rig went into maintenance${q.message ? ` (${q.message})` : ""}: your run was stopped. You keep your place at the head of the queue and are offered the rig first when maintenance ends.`,
          "maintenance",
        );
      } else if (role === "waiting" && lecturerHolds) {
        this.notice(
          "The lecturer took the rig: your run was stopped. You keep your place at the head of the queue and get the rig back when the lecturer hands it back.",
          "preempted",
        );
      } else if (late(this.lastSlotDeadline)) {
        this.notice(
          "Your slot is over: time is up. Your run was stopped and the rig is being stopped and homed for the next student. Join the queue again for another slot.",
          "expired",
        );
      } else {
        this.notice("Your slot was ended by the lecturer (or the server stopped hearing from this tab). You are watching now.", "ended");
      }
    } else if (was === "offered" && role === "observer") {
      if (late(this.lastConfirmDeadline)) this.notice("You did not confirm your turn in time, so you were skipped. Join the queue again to go to the back.", "skipped");
      else this.notice("The lecturer skipped your turn. Join the queue again to go to the back.", "skipped");
    } else if (was === "waiting" && role === "observer") {
      this.notice("The lecturer removed you from the queue.", "removed");
    }
  }

  tick() {
    const now = performance.now();
    tickCountdowns(now);
    // The warning: at WARN_S left in our slot, when someone waits (else the slot renews).
    const q = this.q;
    const warn = this.role === "operator" && q && q.waiting.length > 0 && this.slotDeadline !== null && (this.slotDeadline - now) / 1000 <= WARN_S;
    const box = $("#slot-warning");
    if (warn && box.hidden) {
      $("#slot-warning-text").replaceChildren(
        countdown((this.slotDeadline - now) / 1000, now),
        ` left in your slot. At its end your run is stopped and the rig is homed for ${q.waiting[0].name}.`,
      );
    }
    box.hidden = !warn;
  }

  // --- rendering ---------------------------------------------------------------------------
  render() {
    const q = this.q;
    const at = this.at;
    const h = q.holder;
    const frozen = q.paused;
    // State line: open, paused, maintenance (with the lecturer's message).
    const badge = $("#queue-state");
    badge.textContent = q.maintenance ? "maintenance" : q.paused ? "paused" : "open";
    badge.className = `queue-state ${q.maintenance ? "bad" : q.paused ? "warn" : "ok"}`;
    const msg = $("#queue-message");
    const parts = [];
    if (q.maintenance) parts.push(`Closed for maintenance${q.message ? `: ${q.message}` : ""}. Nobody can join until the lecturer reopens it.`);
    if (q.paused) parts.push("Paused by the lecturer: every clock is stopped and no turn is offered.");
    // The lab database refuses (read-only, full, locked, damaged): the queue runs in memory.
    if (q.store_error) parts.push(`Storage problem (${q.store_error}): the queue is kept in memory and saved once storage is back; runs may be refused.`);
    document.body.dataset.storage = q.store_error ? "degraded" : "ok";
    msg.textContent = parts.join(" ");
    msg.hidden = parts.length === 0;
    document.body.dataset.queueState = q.maintenance ? "maintenance" : q.paused ? "paused" : "open";
    // Who operates, and how long is left.
    const holder = $("#queue-holder");
    if (!h) {
      if (q.handover) {
        const next = q.waiting[0];
        holder.replaceChildren(
          q.handover.making_safe ? "Handing over: the rig is being stopped and homed" : "Handing over",
          next ? el("span", {}, " — next: ", el("b", {}, next.name)) : "",
          " (",
          countdown(q.handover.left_s, at, { frozen: frozen || q.handover.making_safe }),
          ")",
        );
      } else {
        holder.replaceChildren("Nobody operates the rig.");
      }
    } else if (h.role === "lecturer") {
      holder.replaceChildren(el("b", {}, "The lecturer"), " holds the rig.");
    } else if (h.phase === "offered") {
      holder.replaceChildren(el("b", {}, h.name), "'s turn: confirming (", countdown(h.confirm_left_s, at, { frozen }), " left to confirm)");
    } else {
      holder.replaceChildren(
        el("b", {}, h.name),
        " operates · ",
        countdown(h.time_left_s, at, { frozen, className: "countdown slot-left" }),
        " left",
        q.waiting.length ? "" : el("span", { className: "desc" }, " (renews while nobody waits)"),
      );
    }
    // The waiting list.
    const you = q.you && q.you.role === "waiting" ? q.you.position : null;
    const lecturerHolds = h && h.role === "lecturer";
    // ETAs count down only while a student's slot runs (an unconfirmed turn counts a full slot).
    const etaFrozen = frozen || !h || h.phase !== "active" || lecturerHolds;
    const list = $("#queue-list");
    list.replaceChildren(
      ...q.waiting.map((w) =>
        el(
          "li",
          { className: w.position === you ? "me" : "", dataset: { name: w.name, position: String(w.position) } },
          el("span", { className: "q-pos" }, `${w.position}.`),
          el("span", { className: "q-name" }, w.name, w.position === you ? " (you)" : ""),
          el(
            "span",
            { className: "q-eta", title: "estimated wait [m:ss], assuming full slots" },
            lecturerHolds ? "after the lecturer" : "",
            lecturerHolds && w.eta_s > 0 ? " + " : lecturerHolds ? "" : "in ",
            lecturerHolds && w.eta_s <= 0 ? "" : countdown(w.eta_s, at, { frozen: etaFrozen }),
          ),
        ),
      ),
    );
    $("#queue-empty").hidden = q.waiting.length > 0;
    $("#queue-code-note").hidden = !q.class_code_required;
    // This tab's own place.
    const mine = $("#queue-you");
    const role = this.role;
    if (role === "waiting") {
      mine.replaceChildren(`You are #${q.you.position} in the queue · your turn in about `, countdown(q.you.eta_s, at, { frozen: etaFrozen, className: "countdown you-eta" }));
    } else if (role === "offered") {
      mine.replaceChildren("Your turn: confirm it (the prompt at the top).");
    } else if (role === "operator") {
      mine.replaceChildren("Your slot: ", countdown(h ? h.time_left_s : null, at, { frozen }), " left.");
    } else {
      mine.replaceChildren();
    }
    mine.hidden = !["waiting", "offered", "operator"].includes(role);
    $("#queue-leave").hidden = !["waiting", "offered"].includes(role);
    // The prompt.
    const prompt = $("#queue-prompt");
    prompt.hidden = role !== "offered";
    if (role === "offered") {
      $("#queue-prompt-name").textContent = q.you.name || "";
      $("#queue-confirm-left").replaceWith(
        Object.assign(countdown(h ? h.confirm_left_s : null, at, { frozen, className: "countdown" }), { id: "queue-confirm-left" }),
      );
    }
  }

  /** The banner saying why this tab's slot or place ended (null: hide it). */
  notice(text, why = "") {
    const box = $("#queue-notice");
    box.hidden = !text;
    box.dataset.why = why;
    $("#queue-notice-text").textContent = text || "";
  }

  // --- actions -----------------------------------------------------------------------------
  async confirm() {
    const { api, explain, bus } = this.ctx;
    this.unlockAudio();
    $("#queue-confirm").disabled = true;
    try {
      await api.post("/api/queue/confirm");
      toast("Your slot has started: you operate the rig", "ok");
    } catch (err) {
      toast(explain(err));
    } finally {
      $("#queue-confirm").disabled = false;
      bus.emit("queue-poll");
    }
  }

  async leave() {
    const { api, explain, bus } = this.ctx;
    this.leaving = true;
    try {
      await api.delete("/api/queue");
      toast("You left the queue", "ok");
    } catch (err) {
      this.leaving = false;
      if (!(err instanceof ApiError) || ![401, 403].includes(err.status)) {
        toast(explain(err));
        return;
      }
    }
    api.setLease(null);
    bus.emit("queue-poll");
  }

  // --- attention -----------------------------------------------------------------------------
  startFlash() {
    if (this.flashTimer) return;
    let on = false;
    const flip = () => {
      on = !on;
      document.title = on ? FLASH_TITLE : TITLE;
    };
    flip();
    this.flashTimer = setInterval(flip, FLASH_MS);
  }

  stopFlash() {
    if (!this.flashTimer) return;
    clearInterval(this.flashTimer);
    this.flashTimer = null;
    document.title = TITLE;
  }

  /** Browsers let a page play sound only after a user gesture: called on Join and Confirm. */
  unlockAudio() {
    try {
      const AC = window.AudioContext || window.webkitAudioContext;
      if (!AC) return;
      this.audio = this.audio || new AC();
      if (this.audio.state === "suspended") this.audio.resume();
    } catch {
      this.audio = null;
    }
  }

  /** Two short tones (880 Hz, then 1175 Hz), quiet. */
  beep() {
    const ac = this.audio;
    if (!ac) return;
    try {
      const t = ac.currentTime + 0.02;
      for (const [i, f] of [880, 1175].entries()) {
        const osc = ac.createOscillator();
        const gain = ac.createGain();
        osc.frequency.value = f;
        const t0 = t + i * 0.2;
        gain.gain.setValueAtTime(0.0001, t0);
        gain.gain.exponentialRampToValueAtTime(0.15, t0 + 0.02);
        gain.gain.exponentialRampToValueAtTime(0.0001, t0 + 0.16);
        osc.connect(gain).connect(ac.destination);
        osc.start(t0);
        osc.stop(t0 + 0.18);
      }
      this.beeps += 1;
    } catch {
      /* no sound: the prompt and the title still say it */
    }
  }
}
