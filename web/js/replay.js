// Replay panel: a recorded run played through the live strip charts and the 3D view.
//
// "replay-open" {run_id} (the Runs panel's Replay button) starts this viewer's own replay; the
// lecturer's show-to-everyone (GET /api/replay, polled once a second) takes every console over
// until the lecturer ends it or the viewer presses "Back to live" (and may rejoin).
//
// The run is never loaded whole: it is fetched in CHUNK_S windows at full resolution
// (GET /api/runs/{id}/envelope?t0&t1: the rows themselves when they are few enough), the ones
// around the replay time kept (the charts' longest window behind it, PREFETCH chunks ahead),
// the others dropped. The charts draw from a ReplaySource: the loaded rows up to the replay
// time, as a SampleRing over contiguous arrays (no copy per frame).
//
// The overview under the scrubber is the whole run's min/max envelope (one request, a pixel
// column per point), with the recorded events as ticks.
//
// The 3D view: this page's iframe opened viser's websocket as /viser?view=<tag> (view3d.js);
// PUT /api/viz/views/<tag> tells the server what this page's 3D view shows (run, time,
// playing, speed; resent every RESYNC_MS while the 3D view is on, which also covers an
// iframe that connects late or again), and only this viewer's view changes.
//
// The lecturer (state.lecturer: the tab holds the lecturer token) gets "Show to everyone"
// (POST /api/replay from the replay's time, speed and play state) and, while sharing, drives
// the shared replay with the same controls (PUT /api/replay) and ends it (DELETE).
//
// On the bus: emits "replay-view" {source} (null: live again) for the live panel.

import { SampleRing } from "./chart.js";
import { $, el, toast } from "./dom.js";

const CHUNK_S = 5; // [s] of run per fetched window
const KEEP_BEHIND = 3; // chunks kept behind the replay time (the charts show up to 10 s)
const PREFETCH = 2; // chunks fetched ahead of it
const MAX_ROWS_PER_CHUNK = 20000; // px of the window request: rows up to 2·px come whole
const POLL_MS = 1000;
const RESYNC_MS = 2000;
const SPEEDS = [0.25, 1, 4];

/** The loaded rows of a run up to the replay time, shaped like a SampleRing for the charts. */
export class ReplaySource extends SampleRing {
  constructor() {
    super(Infinity); // (start + i) % Infinity === i: contiguous arrays, no wrap
    this.rows = 0; // rows in the block (length: those up to the replay time)
    this.t0 = 0; // [s] the block's span
    this.t1 = -1;
    this.firstDrawnAt = NaN; // performance.now() of the first chart frame drawn from it
  }

  setBlock(fields, cols, rows) {
    this.fields = fields;
    this.cols = cols;
    this.rows = rows;
    this.t0 = rows ? cols.get("t")[0] : 0;
    this.t1 = rows ? cols.get("t")[rows - 1] : -1;
    this.version += 1;
  }

  /** Show the rows up to time `t` [s]. */
  setTime(t) {
    const col = this.cols.get("t");
    if (!col) return;
    let lo = 0;
    let hi = this.rows;
    while (lo < hi) {
      const mid = (lo + hi) >> 1;
      if (col[mid] <= t + 1e-9) lo = mid + 1;
      else hi = mid;
    }
    this.length = lo;
  }

  /** The charts drew these rows (live.js calls it): the first time is the replay's first frame. */
  markDrawn() {
    if (this.length && !Number.isFinite(this.firstDrawnAt)) this.firstDrawnAt = performance.now();
  }

  covers(t) {
    return this.rows > 0 && t >= this.t0 - 1e-9 && t <= this.t1 + 1e-9;
  }

  /** The recorded `field` at the first row with t >= `t` (NaN when not loaded). */
  valueAt(field, t) {
    const col = this.cols.get("t");
    if (!col || !this.cols.has(field)) return NaN;
    let lo = 0;
    let hi = this.rows;
    while (lo < hi) {
      const mid = (lo + hi) >> 1;
      if (col[mid] < t) lo = mid + 1;
      else hi = mid;
    }
    return lo < this.rows ? this.cols.get(field)[lo] : NaN;
  }
}

function randomTag() {
  const b = new Uint8Array(16);
  crypto.getRandomValues(b);
  return Array.from(b, (x) => x.toString(16).padStart(2, "0")).join("");
}

export class ReplayPanel {
  /** `columns()`: the sample columns the charts draw (the live panel's). */
  constructor(ctx, { columns }) {
    this.ctx = ctx;
    this.columns = columns;
    ctx.state.viewTag = ctx.state.viewTag || randomTag();
    this.tag = ctx.state.viewTag;
    this.source = new ReplaySource();
    this.run = null; // {run_id, duration_s, events, fields, mode: "own" | "shared", session}
    this.clock = { t0: 0, wall0: performance.now(), playing: false, speed: 1 };
    this.chunks = new Map(); // k -> {t, cols, rows} | "loading"
    this.block = null; // [kLo, kHi] chunks in the source
    this.generation = 0; // bumps per run opened: late answers of an old run are dropped
    this.dismissed = null; // session of a shared replay this viewer left
    this.shared = { active: false };
    this.stats = { chunksFetched: 0, bytesFetched: 0, firstFrameMs: NaN, openedAt: 0 };
    this.viewPut = { inflight: false, again: false, lastSent: 0 };
    this.overview = null; // {t, lo, hi} of the whole run's envelope (hub angle)
    this.build();
    ctx.bus.on("replay-open", ({ run_id }) => this.openOwn(Number(run_id)));
    ctx.bus.on("lecturer", () => this.updateControls());
    requestAnimationFrame(() => this.tick());
  }

  start() {
    this.poll();
    setInterval(() => this.poll(), POLL_MS);
    setInterval(() => this.resync(), RESYNC_MS);
  }

  /** This viewer's 3D view told again what it shows (a late or new iframe connection). */
  resync() {
    if (!this.ctx.state.view3d) return;
    if (this.run && this.run.mode === "own") this.sendView();
    else if (!this.run && this.shared.active && this.dismissed === this.shared.session) this.view3d({ live: true });
  }

  build() {
    const bar = $("#replay-bar");
    this.bar = bar;
    this.label = $("#replay-label");
    this.playBtn = $("#replay-play");
    this.scrub = $("#replay-scrub");
    this.timeText = $("#replay-time");
    this.eventText = $("#replay-event");
    this.speedBtns = SPEEDS.map((s) => {
      const b = el("button", { type: "button", className: "small", textContent: `${s}×` });
      b.dataset.speed = String(s);
      b.addEventListener("click", () => this.setSpeed(s));
      return b;
    });
    $("#replay-speeds").replaceChildren(...this.speedBtns);
    this.playBtn.addEventListener("click", () => this.setPlaying(!this.clock.playing));
    this.scrubbing = false;
    this.scrub.addEventListener("input", () => this.seek(Number(this.scrub.value)));
    this.scrub.addEventListener("pointerdown", () => (this.scrubbing = true));
    for (const type of ["pointerup", "change", "blur"]) this.scrub.addEventListener(type, () => (this.scrubbing = false));
    $("#replay-prev").addEventListener("click", () => this.stepEvent(-1));
    $("#replay-next").addEventListener("click", () => this.stepEvent(1));
    $("#replay-live").addEventListener("click", () => this.backToLive());
    $("#replay-rejoin").addEventListener("click", () => {
      this.dismissed = null;
      this.poll();
    });
    this.shareBtn = $("#replay-share");
    this.shareBtn.addEventListener("click", () => this.toggleShare());
    this.overviewCanvas = $("#replay-overview");
    window.addEventListener("resize", () => this.drawOverview());
  }

  /** Controls that move the replay: this viewer's own, or the lecturer's shared one. */
  canControl() {
    return Boolean(this.run) && (this.run.mode === "own" || Boolean(this.ctx.state.lecturer));
  }

  // --- the lecturer's show to everyone -------------------------------------------------------
  async toggleShare() {
    if (!this.run || !this.ctx.state.lecturer) return;
    const { api } = this.ctx;
    try {
      if (this.run.mode === "shared") {
        await api.delete("/api/replay");
        this.endShared();
        toast("Replay ended for everyone");
        return;
      }
      const c = this.clock;
      const body = { run_id: this.run.run_id, t_s: this.tNow(), playing: c.playing, speed: c.speed };
      const s = await api.post("/api/replay", body);
      this.view3d(null); // this viewer too follows the shared scene now
      this.followShared(s, performance.now());
      toast(`Run ${this.run.run_id} is shown to everyone`);
    } catch (err) {
      toast(`Show to everyone: ${this.ctx.explain(err)}`);
    }
  }

  /** The lecturer moved the shared replay: PUT /api/replay (this page follows its answer). */
  async putShared(changes) {
    try {
      const s = await this.ctx.api.put("/api/replay", changes);
      this.followShared(s, performance.now(), true);
    } catch (err) {
      toast(`Replay: ${this.ctx.explain(err)}`);
    }
  }

  // --- opening and leaving -------------------------------------------------------------------
  async open(runId, mode, session = null) {
    const gen = ++this.generation;
    this.stats.openedAt = performance.now();
    this.stats.firstFrameMs = NaN;
    let info;
    try {
      // A long run never served before is converted to its column file first (CSV parse:
      // seconds for a 600 s run), hence the long timeout.
      info = await this.ctx.api.get(`/api/replay/runs/${runId}`, { auth: false, timeoutMs: 120000 });
    } catch (err) {
      if (gen === this.generation) toast(`Replay of run ${runId}: ${this.ctx.explain(err)}`);
      return false;
    }
    if (gen !== this.generation) return false;
    this.run = { ...info, mode, session };
    this.chunks.clear();
    this.block = null;
    this.source.setBlock([], new Map(), 0);
    this.source.length = 0;
    this.source.firstDrawnAt = NaN;
    this.scrub.max = String(info.duration_s);
    this.scrub.step = "any";
    this.bar.hidden = false;
    document.body.classList.add("replaying");
    this.label.textContent = `REPLAY (run ${runId})`;
    $("#replay-rejoin").hidden = true;
    this.overview = null;
    this.drawOverview();
    this.fetchOverview(gen);
    this.updateControls();
    this.ctx.bus.emit("replay-view", { source: this.source, panel: this });
    this.ensure(this.tNow()); // its first window now, not at the next animation frame
    return true;
  }

  async openOwn(runId) {
    if (!(runId >= 1)) return;
    if (this.run && this.run.mode === "shared") this.dismissed = this.run.session;
    if (!(await this.open(runId, "own"))) return;
    this.scrollToBar(); // the Runs panel's button is far below the charts
    // Paused at 0 until its first window is here, then it plays (tick): no time runs by unseen.
    this.clock = { t0: 0, wall0: performance.now(), playing: false, speed: 1 };
    this.autoplay = true;
    this.sendView();
    this.updateControls();
  }

  /** The charts and the replay bar into view, below the page's sticky header. */
  scrollToBar() {
    const header = document.querySelector("header");
    const below = header ? header.getBoundingClientRect().bottom : 0;
    const top = this.bar.getBoundingClientRect().top + window.scrollY - below - 8;
    window.scrollTo({ top: Math.max(0, top) });
  }

  /** Forget the run being replayed (its windows, its bar) and give the charts back to live. */
  leaveRun() {
    this.autoplay = false;
    this.generation += 1;
    this.run = null;
    this.bar.hidden = true;
    document.body.classList.remove("replaying");
    this.chunks.clear();
    this.block = null;
  }

  backToLive() {
    const run = this.run;
    if (!run) return;
    this.leaveRun();
    this.source.setBlock([], new Map(), 0);
    this.ctx.bus.emit("replay-view", { source: null });
    if (run.mode === "shared") {
      this.dismissed = run.session;
      $("#replay-rejoin").hidden = false;
      this.view3d({ live: true }); // the others still see the lecturer's replay
    } else {
      this.view3d(null);
    }
  }

  // --- the lecturer's replay -----------------------------------------------------------------
  /** One poll at a time: opening a long run never served before can take longer than the
   * poll interval, and a second poll would start opening it again. */
  async poll() {
    if (this.polling) return;
    this.polling = true;
    try {
      await this.pollOnce();
    } finally {
      this.polling = false;
    }
  }

  async pollOnce() {
    let s;
    try {
      s = await this.ctx.api.get("/api/replay", { auth: false });
    } catch {
      return;
    }
    const received = performance.now();
    const was = this.shared;
    this.shared = s;
    if (!s.active) {
      $("#replay-rejoin").hidden = true;
      if (was.active && this.dismissed === was.session) this.view3d(null); // follow the shared scene
      this.dismissed = null;
      if (this.run && this.run.mode === "shared") this.endShared();
      return;
    }
    if (this.dismissed === s.session) {
      $("#replay-rejoin").hidden = false;
      return;
    }
    if (!this.run || this.run.mode !== "shared" || this.run.session !== s.session || this.run.run_id !== s.run_id) {
      if (this.run && this.run.mode === "own" && this.run.run_id === s.run_id) {
        this.view3d(null); // the same run: keep its loaded rows, follow the shared clock
      } else {
        if ((this.run && this.run.mode === "own") || this.dismissed !== null) this.view3d(null);
        if (!(await this.open(s.run_id, "shared", s.session))) return;
        this.view3d(null); // the shared scene shows it
      }
    }
    this.followShared(s, received);
  }

  /** Follow the lecturer's clock `s` (GET/POST/PUT /api/replay) answered at `received`;
   * re-anchor only on a change or a drift over 50 ms (`force`: always). */
  followShared(s, received, force = false) {
    if (!this.run || !s.active || s.run_id !== this.run.run_id) return;
    if (this.run.mode !== "shared" || this.run.session !== s.session) {
      this.run = { ...this.run, mode: "shared", session: s.session };
      this.dismissed = null;
      $("#replay-rejoin").hidden = true;
    }
    const c = this.clock;
    const mine = this.tNow(received);
    if (force || c.playing !== s.playing || c.speed !== s.speed || Math.abs(mine - s.t_now_s) > 0.05) {
      this.clock = { t0: s.t_now_s, wall0: received, playing: s.playing, speed: s.speed };
    }
    this.updateControls();
  }

  endShared() {
    this.leaveRun();
    this.ctx.bus.emit("replay-view", { source: null });
  }

  // --- the clock and its controls ------------------------------------------------------------
  tNow(now = performance.now()) {
    const c = this.clock;
    const dur = this.run ? this.run.duration_s : 0;
    const t = c.playing ? c.t0 + ((now - c.wall0) / 1000) * c.speed : c.t0;
    return Math.min(Math.max(t, 0), dur);
  }

  /** Move the replay's clock now; the 3D view (own) or the shared replay (lecturer) follows. */
  reanchor(changes) {
    const now = performance.now();
    this.autoplay = false; // a control pressed before the first window: it decides
    this.clock = { ...this.clock, t0: this.tNow(now), wall0: now, ...changes };
    this.updateControls();
    if (this.run.mode === "own") this.sendView();
    else this.putShared({ t_s: this.clock.t0, playing: this.clock.playing, speed: this.clock.speed });
  }

  setPlaying(playing) {
    if (!this.canControl()) return;
    const atEnd = this.tNow() >= this.run.duration_s - 1e-9;
    this.reanchor(playing && atEnd ? { playing, t0: 0 } : { playing });
  }

  setSpeed(speed) {
    if (!this.canControl() || !SPEEDS.includes(speed)) return;
    this.reanchor({ speed });
  }

  seek(t) {
    if (!this.canControl() || !Number.isFinite(t)) return;
    const tt = Math.min(Math.max(t, 0), this.run.duration_s);
    this.reanchor({ t0: tt });
  }

  stepEvent(dir) {
    if (!this.run) return;
    const t = this.tNow();
    const evs = this.run.events;
    const next = dir > 0 ? evs.find((e) => e.t_s > t + 1e-6) : [...evs].reverse().find((e) => e.t_s < t - 1e-6);
    if (next) this.seek(next.t_s);
  }

  updateControls() {
    if (!this.run) return;
    const c = this.clock;
    const shared = this.run.mode === "shared";
    const lecturer = Boolean(this.ctx.state.lecturer);
    for (const b of [this.playBtn, this.scrub, $("#replay-prev"), $("#replay-next"), ...this.speedBtns]) {
      b.disabled = !this.canControl();
    }
    this.bar.classList.toggle("shared", shared);
    $("#replay-by").textContent = shared ? (lecturer ? "shown to everyone by you" : "shown by the lecturer") : "";
    this.shareBtn.hidden = !lecturer;
    this.shareBtn.textContent = shared ? "End for everyone" : "Show to everyone";
    this.playBtn.textContent = c.playing ? "❚❚ Pause" : "▶ Play";
    this.playBtn.setAttribute("aria-pressed", String(c.playing));
    for (const b of this.speedBtns) b.setAttribute("aria-pressed", String(Number(b.dataset.speed) === c.speed));
  }

  // --- this viewer's 3D view -------------------------------------------------------------------
  view3d(body) {
    const path = `/api/viz/views/${this.tag}`;
    const req = body ? this.ctx.api.put(path, body, { auth: false }) : this.ctx.api.delete(path, { auth: false });
    req.catch(() => {}); // no 3D view open (404) or none on this server (503): nothing to follow
  }

  /** Tell the server what this page's 3D view shows now (one request in flight, latest wins). */
  sendView() {
    if (!this.run || this.run.mode !== "own" || !this.ctx.state.view3d) return;
    const p = this.viewPut;
    if (p.inflight) {
      p.again = true;
      return;
    }
    p.inflight = true;
    const c = this.clock;
    const body = { run_id: this.run.run_id, t_s: this.tNow(), playing: c.playing, speed: c.speed };
    const gen = this.generation;
    this.ctx.api
      .put(`/api/viz/views/${this.tag}`, body, { auth: false })
      .catch(() => {})
      .finally(() => {
        p.inflight = false;
        p.lastSent = performance.now();
        if (p.again && gen === this.generation) {
          p.again = false;
          this.sendView();
        }
      });
  }

  // --- data: windows around the replay time ----------------------------------------------------
  fields() {
    const have = new Set(this.run.fields);
    return ["t", ...this.columns().filter((c) => c !== "t" && have.has(c))];
  }

  ensure(t) {
    const run = this.run;
    const last = Math.max(0, Math.ceil(run.duration_s / CHUNK_S) - 1);
    const kt = Math.min(last, Math.max(0, Math.floor(t / CHUNK_S)));
    const lo = Math.max(0, kt - KEEP_BEHIND);
    const hi = Math.min(last, kt + PREFETCH);
    for (const k of this.chunks.keys()) if (k < lo - 1 || k > hi + 1) this.chunks.delete(k);
    // The chunk under the replay time first, then the ones ahead, then behind.
    const order = [kt];
    for (let d = 1; d <= Math.max(PREFETCH, KEEP_BEHIND); d++) {
      if (kt + d <= hi) order.push(kt + d);
      if (kt - d >= lo) order.push(kt - d);
    }
    for (const k of order) if (!this.chunks.has(k)) this.fetchChunk(k);
    this.assemble(kt, lo, hi);
  }

  async fetchChunk(k) {
    const run = this.run;
    const gen = this.generation;
    this.chunks.set(k, "loading");
    const fields = this.fields();
    const t0 = k * CHUNK_S;
    const t1 = Math.min(run.duration_s, (k + 1) * CHUNK_S);
    const q = `columns=${fields.filter((f) => f !== "t").join(",")}&t0=${t0}&t1=${t1}&px=${MAX_ROWS_PER_CHUNK}`;
    let env;
    try {
      env = await this.ctx.api.get(`/api/runs/${run.run_id}/envelope?${q}`, { auth: false, timeoutMs: 20000 });
    } catch (err) {
      if (gen === this.generation) this.chunks.delete(k);
      return;
    }
    if (gen !== this.generation) return;
    const n = env.t.length;
    const cols = new Map([["t", Float64Array.from(env.t, (v) => (v === null ? NaN : v))]]);
    for (const f of fields) {
      if (f === "t") continue;
      const c = env.columns[f];
      const vals = c ? c.values || c.max : null; // decimated only if a chunk held > 2·px rows
      cols.set(f, vals ? Float64Array.from(vals, (v) => (v === null ? NaN : v)) : new Float64Array(n).fill(NaN));
    }
    this.stats.chunksFetched += 1;
    this.stats.bytesFetched += n * fields.length * 8;
    this.chunks.set(k, { cols, rows: n, fields });
    this.block = null;
    this.ensure(this.tNow()); // reassembled now (and the next windows asked) for the next frame
  }

  /** The contiguous loaded chunks around chunk `kt` into the source (only when they changed). */
  assemble(kt, lo, hi) {
    const ready = (k) => {
      const c = this.chunks.get(k);
      return c && c !== "loading";
    };
    if (!ready(kt)) return;
    let a = kt;
    let b = kt;
    while (a - 1 >= lo && ready(a - 1)) a -= 1;
    while (b + 1 <= hi && ready(b + 1)) b += 1;
    if (this.block && this.block[0] === a && this.block[1] === b) return;
    const parts = [];
    for (let k = a; k <= b; k++) parts.push(this.chunks.get(k));
    const fields = parts[0].fields;
    // Adjacent windows share the row at their boundary: keep it once.
    const keep = parts.map((p, i) => {
      if (i === 0 || !p.rows) return 0;
      const prev = parts[i - 1];
      const tPrev = prev.rows ? prev.cols.get("t")[prev.rows - 1] : -Infinity;
      let s = 0;
      while (s < p.rows && p.cols.get("t")[s] <= tPrev) s += 1;
      return s;
    });
    const total = parts.reduce((n, p, i) => n + p.rows - keep[i], 0);
    const cols = new Map();
    for (const f of fields) {
      const out = new Float64Array(total);
      let at = 0;
      parts.forEach((p, i) => {
        out.set(p.cols.get(f).subarray(keep[i], p.rows), at);
        at += p.rows - keep[i];
      });
      cols.set(f, out);
    }
    this.source.setBlock(fields, cols, total);
    this.block = [a, b];
  }

  // --- the overview: the whole run's envelope under the scrubber --------------------------------
  async fetchOverview(gen) {
    const run = this.run;
    const col = ["hub_angle", "reference"].filter((c) => run.fields.includes(c));
    if (!col.length) return;
    const px = Math.max(50, Math.min(2000, Math.round(this.overviewCanvas.clientWidth || 600)));
    let env;
    try {
      env = await this.ctx.api.get(`/api/runs/${run.run_id}/envelope?columns=${col.join(",")}&px=${px}`, { auth: false, timeoutMs: 20000 });
    } catch {
      return; // the scrubber works without it
    }
    if (gen !== this.generation) return;
    const num = (a) => Float64Array.from(a || [], (v) => (v === null ? NaN : v));
    const tr = env.columns[col[0]];
    const ref = col[1] ? env.columns[col[1]] : null;
    this.overview = {
      t: num(env.t),
      lo: num(tr.min || tr.values),
      hi: num(tr.max || tr.values),
      ref: ref ? num(ref.max || ref.values) : null,
      points: env.t.length,
      decimated: env.decimated,
    };
    this.stats.overviewPoints = env.t.length;
    this.drawOverview();
  }

  drawOverview() {
    const cv = this.overviewCanvas;
    if (!cv || !this.run) return;
    const dpr = window.devicePixelRatio || 1;
    const w = Math.max(1, Math.round(cv.clientWidth * dpr));
    const h = Math.max(1, Math.round(cv.clientHeight * dpr));
    if (cv.width !== w || cv.height !== h) {
      cv.width = w;
      cv.height = h;
    }
    const g = cv.getContext("2d");
    g.clearRect(0, 0, w, h);
    const dur = this.run.duration_s || 1;
    const x = (t) => (t / dur) * w;
    g.fillStyle = "#9a6700";
    for (const e of this.run.events) g.fillRect(Math.round(x(e.t_s)), 0, Math.max(1, dpr), h);
    const o = this.overview;
    if (!o || !o.points) return;
    let ymin = Infinity;
    let ymax = -Infinity;
    for (let i = 0; i < o.points; i++) {
      if (o.lo[i] < ymin) ymin = o.lo[i];
      if (o.hi[i] > ymax) ymax = o.hi[i];
    }
    if (!(ymax > ymin)) [ymin, ymax] = [ymin - 1, ymin + 1];
    const y = (v) => h - 2 - ((v - ymin) / (ymax - ymin)) * (h - 4);
    g.strokeStyle = "#0550ae";
    g.lineWidth = dpr;
    g.beginPath();
    for (let i = 0; i < o.points; i++) {
      g.moveTo(x(o.t[i]), y(o.lo[i]));
      g.lineTo(x(o.t[i]) + dpr * 0.5, y(o.hi[i]));
    }
    g.stroke();
  }

  // --- every frame ---------------------------------------------------------------------------
  tick() {
    requestAnimationFrame(() => this.tick());
    if (!this.run) return;
    const t = this.tNow();
    this.ensure(t);
    this.source.setTime(t);
    if (this.autoplay && this.source.covers(t)) {
      this.autoplay = false;
      if (this.run.mode === "own") this.reanchor({ playing: true });
    }
    if (!Number.isFinite(this.stats.firstFrameMs) && Number.isFinite(this.source.firstDrawnAt)) {
      this.stats.firstFrameMs = this.source.firstDrawnAt - this.stats.openedAt;
    }
    if (this.clock.playing && t >= this.run.duration_s && this.run.mode === "own") this.reanchor({ playing: false });
    if (!this.scrubbing) this.scrub.value = String(t);
    this.timeText.textContent = `${t.toFixed(2)} / ${this.run.duration_s.toFixed(2)} s`;
    const past = this.run.events.filter((e) => e.t_s <= t + 1e-6);
    const ev = past[past.length - 1];
    this.eventText.textContent = ev ? `${ev.label} at ${ev.t_s.toFixed(2)} s` : "";
  }

  // --- for tests (window.flexlab.replay) -------------------------------------------------------
  status() {
    return {
      active: Boolean(this.run),
      mode: this.run ? this.run.mode : null,
      run_id: this.run ? this.run.run_id : null,
      t: this.run ? this.tNow() : null,
      playing: this.clock.playing,
      speed: this.clock.speed,
      loaded_rows: this.source.rows,
      shown_rows: this.source.length,
      chunks: [...this.chunks.keys()].sort((a, b) => a - b),
      tag: this.tag,
      share_button: this.shareBtn.hidden ? null : this.shareBtn.textContent,
      ...this.stats,
    };
  }
}
