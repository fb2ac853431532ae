// Live panel: the stream into a sample ring, four strip charts built from the sample schema,
// pause and zoom, the "Now" readouts and the frame-rate line. During a replay ("replay-view"
// {source} on the bus, from replay.js) the same charts and readouts draw the recorded rows up
// to the replay time instead; the stream keeps filling the live ring meanwhile.

import { SampleRing, StripChart } from "./chart.js";
import { $, el } from "./dom.js";
import { VIEW_FPS_MAX } from "./pacer.js";
import { RateWindow } from "./rate.js";
import { LiveStream } from "./stream.js";

const MAX_SPAN_S = 10;
const MIN_SPAN_S = 0.05;
const PALETTE = ["#0550ae", "#1a7f37", "#cf222e", "#8250df", "#bf8700", "#0969da", "#24292f"];
const REFERENCE_COLOR = "#e36209";

// Which columns each chart shows, by unit and kind (the schema's own words), not by a list.
const CHARTS = [
  {
    id: "chart-angle",
    title: "Angles",
    minSpan: 0.2,
    digits: 3,
    pick: (c) => c.unit === "rad",
    // The reference (a command) dashed, drawn first so the measured angles lie over it.
    style: (c) => (c.kind === "command" ? { color: REFERENCE_COLOR, dash: [8, 5], width: 2, first: true } : {}),
  },
  {
    id: "chart-tip",
    title: "Tip deflection",
    minSpan: 2,
    digits: 2,
    pick: (c, s) => c.unit === "m" && !s.modes.includes(c.name),
    style: () => ({ color: "#8250df", width: 2 }),
  },
  {
    id: "chart-strain",
    title: "Strains",
    minSpan: 20,
    digits: 1,
    pick: (c, s) => s.strains.includes(c.name),
    label: (c, s) => `gauge ${s.strains.indexOf(c.name) + 1}`,
    style: (c, s) => ({ color: ["#cf222e", "#0969da", "#1a7f37", "#8250df", "#bf8700"][s.strains.indexOf(c.name) % 5], width: 1.5 }),
  },
  {
    id: "chart-torque",
    title: "Torque",
    minSpan: 0.5,
    digits: 3,
    pick: (c) => c.unit === "N m" && c.kind === "command",
    // The applied torque solid, the controller's request dashed under it.
    style: (c, s, i) => (i === 0 ? { color: "#24292f", width: 2 } : { color: "#bf8700", width: 1.5, dash: [4, 3], first: true }),
    torqueLimit: true,
  },
];

export class LivePanel {
  constructor(ctx, { maxFps, pacer }) {
    this.ctx = ctx;
    this.pacer = pacer;
    this.maxFps = maxFps;
    this.ring = new SampleRing(16384);
    this.charts = [];
    this.view = { paused: false, span: MAX_SPAN_S, frozen: null, t0: 0, t1: MAX_SPAN_S };
    this.stats = { chartFrames: 0, chartFps: 0, pageFps: 0, stream: null, lastDrawMs: 0, seenModes: {} };
    this.drawTimes = []; // [ms] the charts' own drawing time, last 240 frames
    this.chartRate = new RateWindow();
    this.pageRate = new RateWindow();
    this.lastDraw = -Infinity;
    this.lastReadout = 0;
    this.readouts = [];
    const wsUrl = `${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/api/stream`;
    this.replay = null; // a ReplaySource while a recorded run is replayed
    ctx.bus.on("replay-view", ({ source }) => {
      this.replay = source || null;
      if (this.replay && this.view.paused) this.setPaused(false);
    });
    this.stream = new LiveStream(wsUrl, {
      onFrame: (frame) => this.onFrame(frame),
      onStatus: (connected) => {
        const via = this.stream.stats.via === "bus" ? " (bus)" : "";
        $("#stream-state").textContent = connected ? `live${via}` : "live view reconnecting";
        $("#stream-state").className = connected ? "conn ok" : "conn bad";
      },
    });
    this.stats.stream = this.stream.stats;
    ctx.streamConnected = () => this.stream.stats.connected;
    $("#pause").addEventListener("click", () => this.setPaused(!this.view.paused));
    $("#zoom-in").addEventListener("click", () => this.zoom(0.5));
    $("#zoom-out").addEventListener("click", () => this.zoom(2));
    $("#zoom-reset").addEventListener("click", () => this.resetZoom());
  }

  /** Build the charts and readouts from the schema, then start streaming and drawing. */
  start(schema) {
    this.schema = schema;
    for (const def of CHARTS) {
      const picked = schema.columns.filter((c) => c.kind !== "true" && def.pick(c, schema));
      if (!picked.length) continue;
      const styled = picked.map((c, i) => ({ c, st: def.style(c, schema, i) }));
      styled.sort((a, b) => Number(Boolean(b.st.first)) - Number(Boolean(a.st.first)));
      const { unit, scale } = schema.display(picked[0].name);
      let k = 0; // the palette goes to the series without a colour of their own
      const series = styled.map(({ c, st }) => ({
        key: c.name,
        label: def.label ? def.label(c, schema) : schema.label(c.name),
        color: st.color || PALETTE[k++ % PALETTE.length],
        width: st.width ?? (k === 1 ? 2.5 : 2),
        dash: st.dash,
        scale,
      }));
      const opts = { title: def.title, unit, minSpan: def.minSpan, digits: def.digits, series };
      if (def.torqueLimit) {
        const lim = () => this.ctx.state.torqueLimit;
        opts.fixedRange = () => (lim() ? [-1.12 * lim(), 1.12 * lim()] : null);
        opts.hlines = () =>
          lim()
            ? [
                { y: lim(), label: `limit +${lim()} ${unit}`, color: "#cf222e" },
                { y: -lim(), label: `limit −${lim()} ${unit}`, color: "#cf222e" },
              ]
            : [];
      }
      const chart = new StripChart(document.getElementById(def.id), opts);
      this.charts.push(chart);
      this.attachInteraction(chart);
      // The "Now" panel: the first series of each chart but the strains, then time.
      if (def.id !== "chart-strain") for (const s of series) this.readouts.push({ ...s, unit });
    }
    const list = $("#readouts");
    list.replaceChildren();
    this.readouts.push({ key: "t", label: "time", unit: "s", scale: 1 });
    for (const r of this.readouts) {
      r.dd = el("dd", { textContent: "–" });
      r.dd.dataset.field = r.key;
      list.append(el("dt", { textContent: r.label }), r.dd);
    }
    this.updateSpanLabel();
    this.stream.start();
    requestAnimationFrame((now) => this.drawLoop(now));
  }

  onFrame(frame) {
    const ring = this.ring;
    ring.setFields(frame.fields);
    const rows = frame.samples.map((r) => r.map((v) => (v === null ? NaN : v)));
    ring.push(rows);
    const modeIdx = ring.fields.indexOf("mode");
    if (modeIdx < 0 || !rows.length) return;
    for (const r of rows) this.stats.seenModes[this.schema.modeName(r[modeIdx])] = true;
    this.ctx.bus.emit("stream-mode", { mode: this.schema.modeName(rows[rows.length - 1][modeIdx]) });
  }

  // --- the window shown: live (last `span` seconds) or paused on a frozen copy -------------
  currentWindow() {
    const v = this.view;
    if (this.replay) {
      const src = this.replay;
      const tEnd = src.length ? src.last("t") : 0;
      return [src, tEnd - v.span, tEnd];
    }
    if (v.paused) return [v.frozen, v.t0, v.t1];
    const tEnd = this.ring.length ? this.ring.last("t") : v.span;
    return [this.ring, tEnd - v.span, tEnd];
  }

  setPaused(paused) {
    const v = this.view;
    if (paused === v.paused) return;
    if (paused) {
      v.frozen = this.ring.clone();
      const tEnd = this.ring.length ? this.ring.last("t") : v.span;
      v.t1 = tEnd;
      v.t0 = tEnd - v.span;
    } else {
      v.frozen = null;
      for (const c of this.charts) c.selection = null;
    }
    v.paused = paused;
    $("#pause").textContent = paused ? "▶ Live" : "❚❚ Pause";
    $("#pause").setAttribute("aria-pressed", String(paused));
    document.body.classList.toggle("paused", paused);
  }

  zoom(factor, tCenter = null) {
    const v = this.view;
    if (!v.paused) {
      v.span = Math.min(MAX_SPAN_S, Math.max(MIN_SPAN_S, v.span * factor));
    } else {
      const src = v.frozen;
      const lo = src.length ? src.first("t") : 0;
      const hi = src.length ? src.last("t") : MAX_SPAN_S;
      const c = tCenter ?? (v.t0 + v.t1) / 2;
      const span = Math.min(MAX_SPAN_S, hi - lo || MAX_SPAN_S, Math.max(MIN_SPAN_S, (v.t1 - v.t0) * factor));
      let t0 = c - (c - v.t0) * (span / (v.t1 - v.t0));
      t0 = Math.max(lo, Math.min(t0, hi - span));
      v.t0 = t0;
      v.t1 = t0 + span;
    }
    this.updateSpanLabel();
  }

  resetZoom() {
    const v = this.view;
    v.span = MAX_SPAN_S;
    if (v.paused && v.frozen.length) {
      v.t1 = v.frozen.last("t");
      v.t0 = v.t1 - MAX_SPAN_S;
    }
    for (const c of this.charts) c.selection = null;
    this.updateSpanLabel();
  }

  updateSpanLabel() {
    const v = this.view;
    const span = v.paused ? v.t1 - v.t0 : v.span;
    $("#span-label").textContent = `${span >= 1 ? span.toFixed(1) : span.toFixed(2)} s window`;
  }

  attachInteraction(chart) {
    const canvas = chart.canvas;
    canvas.addEventListener(
      "wheel",
      (e) => {
        e.preventDefault();
        this.zoom(e.deltaY > 0 ? 1.25 : 0.8, chart.timeAt(e.clientX));
      },
      { passive: false },
    );
    let dragStart = null;
    canvas.addEventListener("pointerdown", (e) => {
      const t = chart.timeAt(e.clientX);
      if (t === null || this.replay) return; // a replay is scrubbed on its own bar
      if (!this.view.paused) this.setPaused(true);
      dragStart = t;
      canvas.setPointerCapture(e.pointerId);
    });
    canvas.addEventListener("pointermove", (e) => {
      const t = chart.timeAt(e.clientX);
      for (const c of this.charts) c.hoverT = t;
      if (dragStart !== null && t !== null) for (const c of this.charts) c.selection = [dragStart, t];
    });
    canvas.addEventListener("pointerleave", () => {
      for (const c of this.charts) c.hoverT = null;
    });
    canvas.addEventListener("pointerup", (e) => {
      const t = chart.timeAt(e.clientX);
      if (dragStart !== null && t !== null && Math.abs(t - dragStart) > 0.02) {
        this.view.t0 = Math.min(dragStart, t);
        this.view.t1 = Math.max(dragStart, t);
        this.updateSpanLabel();
      }
      dragStart = null;
      for (const c of this.charts) c.selection = null;
    });
    canvas.addEventListener("dblclick", () => {
      this.resetZoom();
      this.setPaused(false);
    });
  }

  // --- drawing -----------------------------------------------------------------------------
  /** Draw the charts now (after a resize; the draw loop does it at its next frame anyway). */
  drawNow() {
    const [src, t0, t1] = this.currentWindow();
    for (const c of this.charts) c.draw(src, t0, t1);
  }

  drawLoop(now) {
    requestAnimationFrame((t) => this.drawLoop(t));
    // The page's own frame rate, whatever ?fps= lets the charts draw: what the pacer watches.
    this.stats.pageFps = this.pageRate.tick(now);
    if (now - this.lastDraw < 1000 / this.maxFps - 2) return;
    this.lastDraw = now;
    const [src, t0, t1] = this.currentWindow();
    const start = performance.now();
    for (const c of this.charts) c.draw(src, t0, t1);
    if (src === this.replay) src.markDrawn();
    this.stats.lastDrawMs = performance.now() - start;
    this.drawTimes.push(this.stats.lastDrawMs);
    if (this.drawTimes.length > 240) this.drawTimes.shift();
    this.stats.chartFrames += 1;
    this.stats.chartFps = this.chartRate.tick(now);
    this.updateReadouts();
  }

  /** Median time [ms] the charts took to draw, over the last 240 frames. */
  drawMsMedian() {
    const sorted = [...this.drawTimes].sort((a, b) => a - b);
    return sorted.length ? sorted[Math.floor(sorted.length / 2)] : NaN;
  }

  updateReadouts() {
    const now = performance.now();
    if (now - this.lastReadout < 150) return;
    this.lastReadout = now;
    const s = this.stream.stats;
    const pacer = this.pacer;
    const capped = this.ctx.state.view3d && pacer.win && pacer.fps < VIEW_FPS_MAX ? ` · 3D ≤ ${pacer.fps} fps` : "";
    $("#stats").textContent = `charts ${this.stats.chartFps} fps · stream ${s.fps} frames/s${s.lostFrames ? ` · ${s.lostFrames} lost` : ""}${capped}`;
    const src = this.replay || this.ring;
    if (!src.length) return;
    for (const r of this.readouts) {
      const v = src.last(r.key);
      const digits = r.unit === "s" ? 2 : 3;
      let text = `${(v * r.scale).toFixed(digits)} ${r.unit}`;
      if (r.unit === "rad") text += ` (${((v * 180) / Math.PI).toFixed(1)}°)`;
      r.dd.textContent = text;
    }
  }

  // --- for tests and for the curious (window.flexlab) --------------------------------------
  /** The sample columns the charts draw (what a replay fetches). */
  chartKeys() {
    return [...new Set(this.charts.flatMap((c) => c.series.map((s) => s.key)))];
  }

  /** The streamed value of `field` at the first sample with t >= `t` (NaN if none yet); during
   * a replay, the recorded value among the rows loaded ([s] from the run's first row). */
  valueAt(field, t) {
    if (this.replay) return this.replay.valueAt(field, t);
    const i = this.ring.lowerBound(t);
    return i < this.ring.length && this.ring.cols.has(field) ? this.ring.get(field, i) : NaN;
  }

  /** Largest |value| of `field` over the samples in the ring. */
  maxAbs(field) {
    let m = 0;
    for (let i = 0; i < this.ring.length; i++) m = Math.max(m, Math.abs(this.ring.get(field, i)));
    return m;
  }
}
