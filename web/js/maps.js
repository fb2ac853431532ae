// Maps panel: a gain map of the live controller over two of its gains (POST /api/maps, polled),
// drawn as a heatmap of one metric with the stability boundary (|λ| = 1, red) and the points
// the supervisor would fault (×). Hover reads a point out; a click (operator only) sets those
// gains, asking first outside the stable region; "Run here" runs them on the rig and puts the
// measured metric beside the prediction as a ringed marker; "Class overlay" draws every
// recorded run of this controller (GET /api/runs) as a dot at its gains, coloured alike.

import { $, el, human, setStatus } from "./dom.js";

const POLL_MS = 300; // a map takes seconds; its progress is read this often
const RUN_POLL_MS = 500; // how often the runs index is read while a run records
const STEP_KINDS = ["step", "ramp", "trapezoid", "minimum_jerk"];
const DEFAULT_AXES = {
  strain_feedback: [["kp", 0.5, 6], ["kv", 0.1, 3]],
  joint_pd: [["kp", 0.5, 6], ["kd", 0.05, 2]],
};
const METRICS = {
  settling_time_s: ["settling time", "s"],
  overshoot_pct: ["overshoot", "%"],
  rise_time_s: ["rise time", "s"],
  peak_tip_deflection_m: ["peak tip deflection", "m"],
  peak_torque_nm: ["peak torque", "N·m"],
  torque_rms_nm: ["torque rms", "N·m"],
  saturation_fraction: ["saturated fraction", ""],
  spectral_radius: ["|λ| max", ""],
  delay_margin_s: ["delay margin", "s"],
};
// viridis at nine stops: the map's colour scale
const VIRIDIS = [
  [68, 1, 84], [71, 44, 122], [59, 81, 139], [44, 113, 142], [33, 144, 141],
  [39, 173, 129], [92, 200, 99], [170, 220, 50], [253, 231, 37],
];

function colour(f) {
  const t = Math.min(1, Math.max(0, f)) * (VIRIDIS.length - 1);
  const i = Math.min(VIRIDIS.length - 2, Math.floor(t));
  const a = VIRIDIS[i], b = VIRIDIS[i + 1], u = t - i;
  return `rgb(${a.map((v, k) => Math.round(v + u * (b[k] - v))).join(",")})`;
}

const fmt = (v) => (typeof v === "number" && Number.isFinite(v) ? Number(v.toPrecision(4)) : "–");

/** A recorded run's measured value of a map metric (on the gauge estimate of the tip angle). */
export function measured(run, metric) {
  const m = run.metrics || {};
  const step = m.step_true_tip_angle || m.step_tip_angle || {};
  const pick = {
    settling_time_s: step.settling_time,
    overshoot_pct: step.overshoot,
    rise_time_s: step.rise_time,
    peak_tip_deflection_m: m.peak_true_tip_deflection_m ?? m.peak_tip_deflection_m,
    peak_torque_nm: m.peak_torque_nm,
  }[metric];
  return typeof pick === "number" ? pick : null;
}

export class MapsPanel {
  constructor(ctx) {
    this.ctx = ctx;
    this.map = null; // the finished job's result
    this.job = null;
    this.status = "idle";
    this.chosen = null; // {ix, iy}
    this.markers = []; // [{ix, iy, x, y, measured, predicted, runId}]
    this.overlay = []; // [{x, y, value, id}]
    this.controllers = [];
    this.canvas = $("#maps-canvas");
    this.canvas.addEventListener("mousemove", (e) => this.hover(e));
    this.canvas.addEventListener("click", (e) => this.click(e));
    $("#maps-compute").addEventListener("click", () => this.start());
    $("#maps-metric").addEventListener("change", () => this.draw());
    $("#maps-run").addEventListener("click", () => this.runHere());
    $("#maps-overlay").addEventListener("change", () => this.loadOverlay());
    $("#maps-metric").replaceChildren(...Object.entries(METRICS).map(([k, [label]]) => el("option", { value: k }, label)));
    ctx.bus.on("lease", () => this.updateButtons());
    ctx.bus.on("controller", () => this.fillAxes());
    ctx.bus.on("state", () => this.fillAxes());
    ctx.bus.on("runs-changed", () => $("#maps-overlay").checked && this.loadOverlay());
  }

  async load() {
    this.controllers = await this.ctx.api.get("/api/controllers", { auth: false });
    this.fillAxes();
  }

  /** Axis choices: the live controller's numeric gains, with sensible ranges. */
  fillAxes() {
    const name = this.ctx.state.controller?.name;
    const c = this.controllers.find((x) => x.name === name);
    if (!c || this.axesFor === name) return;
    this.axesFor = name;
    const props = c.gains_schema?.properties || {};
    const numeric = Object.keys(props).filter((k) => ["number", "integer"].includes(props[k].type));
    const defaults = DEFAULT_AXES[name] || numeric.slice(0, 2).map((k) => {
      const v = Number(c.defaults[k]) || 1;
      return [k, Math.max(props[k].minimum ?? 0, v / 4), v * 2];
    });
    for (const [axis, [gain, lo, hi]] of [["x", defaults[0]], ["y", defaults[1]]]) {
      if (!gain) continue;
      const sel = $(`#maps-${axis}-gain`);
      sel.replaceChildren(...numeric.map((k) => el("option", { value: k }, k)));
      sel.value = gain;
      $(`#maps-${axis}-lo`).value = lo;
      $(`#maps-${axis}-hi`).value = hi;
    }
    $("#maps-law").textContent = human(name);
  }

  body() {
    const { state } = this.ctx;
    const axis = (a) => ({
      gain: $(`#maps-${a}-gain`).value,
      lo: Number($(`#maps-${a}-lo`).value),
      hi: Number($(`#maps-${a}-hi`).value),
      n: Number($(`#maps-${a}-n`).value),
    });
    const body = {
      controller: { name: state.controller.name, gains: state.controller.gains },
      duration_s: Number($("#maps-duration").value) || 3,
      x: axis("x"),
      y: axis("y"),
    };
    // the live reference when it is a move (the map's settling needs one), else a 1 rad step
    const ref = state.reference;
    if (ref && STEP_KINDS.includes(ref.kind)) body.reference = ref;
    return body;
  }

  async start() {
    const { api, explain } = this.ctx;
    if (!this.ctx.state.controller) return;
    if (this.job && ["queued", "running"].includes(this.status)) await api.delete(`/api/maps/${this.job.id}`, { auth: false }).catch(() => {});
    this.request = this.body();
    this.status = "queued";
    try {
      this.job = await api.post("/api/maps", this.request, { auth: false });
    } catch (err) {
      this.status = "failed";
      setStatus("#maps-status", explain(err), "error");
      return;
    }
    this.poll();
  }

  async poll() {
    const { api, explain } = this.ctx;
    let job;
    try {
      job = await api.get(`/api/maps/${this.job.id}`, { auth: false, timeoutMs: 20000 });
    } catch (err) {
      setStatus("#maps-status", explain(err), "error");
      return;
    }
    this.status = job.status;
    if (job.status === "queued" || job.status === "running") {
      setStatus("#maps-status", `${job.status}… ${Math.round(100 * job.progress)} %`, "pending");
      setTimeout(() => this.poll(), POLL_MS);
      return;
    }
    if (job.status !== "done") {
      setStatus("#maps-status", job.error?.message || job.status, "error");
      return;
    }
    this.map = job.result;
    this.map.duration_s = this.request.duration_s;
    this.chosen = null;
    this.markers = [];
    const n = this.map.stable.flat();
    const faults = this.map.mode.flat().filter((m) => m === "FAULT").length;
    setStatus("#maps-status", `${n.length} points in ${job.seconds} s: ${n.filter(Boolean).length} stable, ${faults} would fault`);
    $("#maps-png").href = `/api/maps/${job.id}.png?metric=${$("#maps-metric").value}`;
    $("#maps-csv").href = `/api/maps/${job.id}.csv`;
    this.draw();
    this.updateButtons();
    if ($("#maps-overlay").checked) this.loadOverlay();
  }

  // --- geometry -----------------------------------------------------------------------
  frame() {
    const c = this.canvas;
    const w = c.clientWidth || 480, h = c.clientHeight || 320;
    const dpr = window.devicePixelRatio || 1;
    if (c.width !== Math.round(w * dpr)) {
      c.width = Math.round(w * dpr);
      c.height = Math.round(h * dpr);
    }
    return { w, h, dpr, left: 52, right: w - 70, top: 10, bottom: h - 34 };
  }

  /** The cell (ix, iy) under canvas coordinates, or null. */
  cellAt(px, py) {
    if (!this.map) return null;
    const f = this.frame();
    const nx = this.map.x.values.length, ny = this.map.y.values.length;
    const ix = Math.floor(((px - f.left) / (f.right - f.left)) * nx);
    const iy = Math.floor(((f.bottom - py) / (f.bottom - f.top)) * ny);
    return ix >= 0 && ix < nx && iy >= 0 && iy < ny ? { ix, iy } : null;
  }

  /** Canvas coordinates (CSS px) of a cell's centre: for the tests. */
  cellCenter(ix, iy) {
    const f = this.frame();
    const nx = this.map.x.values.length, ny = this.map.y.values.length;
    return { x: f.left + ((ix + 0.5) / nx) * (f.right - f.left), y: f.bottom - ((iy + 0.5) / ny) * (f.bottom - f.top) };
  }

  /** Canvas position of gains (x, y), between the cell centres (log axes in log space). */
  position(x, y) {
    const f = this.frame();
    const place = (vals, v, log) => {
      const t = (u) => (log ? Math.log(u) : u);
      const n = vals.length, a = t(vals[0]), b = t(vals[n - 1]);
      return (0.5 + ((t(v) - a) / (b - a)) * (n - 1)) / n;
    };
    return {
      x: f.left + place(this.map.x.values, x, this.map.x.log) * (f.right - f.left),
      y: f.bottom - place(this.map.y.values, y, this.map.y.log) * (f.bottom - f.top),
    };
  }

  range(metric) {
    const vals = this.map.metrics[metric].flat().filter((v) => typeof v === "number");
    return vals.length ? [Math.min(...vals), Math.max(...vals)] : [0, 1];
  }

  // --- drawing ------------------------------------------------------------------------
  draw() {
    if (!this.map) return;
    const metric = $("#maps-metric").value;
    if (this.job) $("#maps-png").href = `/api/maps/${this.job.id}.png?metric=${metric}`;
    const f = this.frame();
    const g = this.canvas.getContext("2d");
    g.setTransform(f.dpr, 0, 0, f.dpr, 0, 0);
    g.clearRect(0, 0, f.w, f.h);
    const { x, y, metrics, stable, mode } = this.map;
    const nx = x.values.length, ny = y.values.length;
    const cw = (f.right - f.left) / nx, ch = (f.bottom - f.top) / ny;
    const [lo, hi] = this.range(metric);
    const z = metrics[metric];
    for (let iy = 0; iy < ny; iy++) {
      for (let ix = 0; ix < nx; ix++) {
        const v = z[iy][ix];
        g.fillStyle = typeof v === "number" ? colour(hi > lo ? (v - lo) / (hi - lo) : 0.5) : "#ddd";
        g.fillRect(f.left + ix * cw, f.bottom - (iy + 1) * ch, cw + 0.5, ch + 0.5);
        if (mode[iy][ix] === "FAULT") {
          g.strokeStyle = "#000";
          g.lineWidth = 1;
          const cx = f.left + (ix + 0.5) * cw, cy = f.bottom - (iy + 0.5) * ch, r = Math.min(cw, ch) * 0.25;
          g.beginPath();
          g.moveTo(cx - r, cy - r); g.lineTo(cx + r, cy + r);
          g.moveTo(cx + r, cy - r); g.lineTo(cx - r, cy + r);
          g.stroke();
        }
      }
    }
    // the stability boundary: every cell edge between a stable and an unstable point
    g.strokeStyle = "#e00";
    g.lineWidth = 2.5;
    g.beginPath();
    for (let iy = 0; iy < ny; iy++) {
      for (let ix = 0; ix < nx; ix++) {
        const x0 = f.left + ix * cw, y0 = f.bottom - iy * ch;
        if (ix + 1 < nx && stable[iy][ix] !== stable[iy][ix + 1]) { g.moveTo(x0 + cw, y0); g.lineTo(x0 + cw, y0 - ch); }
        if (iy + 1 < ny && stable[iy][ix] !== stable[iy + 1][ix]) { g.moveTo(x0, y0 - ch); g.lineTo(x0 + cw, y0 - ch); }
      }
    }
    g.stroke();
    this.axes(g, f, lo, hi, metric);
    for (const dot of this.overlay) this.dot(g, dot, lo, hi, 4, "#fff");
    if (this.chosen) {
      const c = this.cellCenter(this.chosen.ix, this.chosen.iy);
      g.strokeStyle = "#fff";
      g.lineWidth = 2;
      g.strokeRect(c.x - cw / 2, c.y - ch / 2, cw, ch);
    }
    for (const m of this.markers) {
      // beside the prediction: the measured value, ringed, half a cell to the right
      const c = this.cellCenter(m.ix, m.iy);
      this.dot(g, { x: null, y: null, px: c.x + Math.max(cw, 8), py: c.y, value: m.measured }, lo, hi, 7, "#f0f");
    }
  }

  dot(g, d, lo, hi, r, ring) {
    const p = d.px !== undefined ? { x: d.px, y: d.py } : this.position(d.x, d.y);
    g.beginPath();
    g.arc(p.x, p.y, r, 0, 2 * Math.PI);
    g.fillStyle = typeof d.value === "number" ? colour(hi > lo ? (d.value - lo) / (hi - lo) : 0.5) : "#999";
    g.fill();
    g.lineWidth = 2;
    g.strokeStyle = ring;
    g.stroke();
  }

  axes(g, f, lo, hi, metric) {
    g.fillStyle = "#222";
    g.font = "11px sans-serif";
    const { x, y } = this.map;
    g.textAlign = "center";
    for (const i of [0, Math.floor((x.values.length - 1) / 2), x.values.length - 1]) {
      g.fillText(fmt(x.values[i]), this.cellCenter(i, 0).x, f.bottom + 13);
    }
    g.fillText(x.name, (f.left + f.right) / 2, f.bottom + 28);
    g.textAlign = "right";
    for (const i of [0, Math.floor((y.values.length - 1) / 2), y.values.length - 1]) {
      g.fillText(fmt(y.values[i]), f.left - 4, this.cellCenter(0, i).y + 4);
    }
    g.save();
    g.translate(12, (f.top + f.bottom) / 2);
    g.rotate(-Math.PI / 2);
    g.textAlign = "center";
    g.fillText(y.name, 0, 0);
    g.restore();
    // colour bar
    const bx = f.right + 14, bw = 12;
    for (let i = 0; i < 64; i++) {
      g.fillStyle = colour(i / 63);
      g.fillRect(bx, f.bottom - ((i + 1) / 64) * (f.bottom - f.top), bw, (f.bottom - f.top) / 64 + 1);
    }
    g.fillStyle = "#222";
    g.textAlign = "left";
    g.fillText(fmt(hi), bx + bw + 3, f.top + 9);
    g.fillText(fmt(lo), bx + bw + 3, f.bottom);
    g.fillText(METRICS[metric][1], bx, f.bottom + 13);
  }

  // --- interaction --------------------------------------------------------------------
  point(cell) {
    const { x, y, metrics, stable, mode, reason } = this.map;
    return {
      x: x.values[cell.ix], y: y.values[cell.iy], stable: stable[cell.iy][cell.ix],
      mode: mode[cell.iy][cell.ix], reason: reason[cell.iy][cell.ix],
      value: (m) => metrics[m][cell.iy][cell.ix],
    };
  }

  hover(e) {
    const cell = this.cellAt(e.offsetX, e.offsetY);
    if (!cell) return;
    const p = this.point(cell);
    const metric = $("#maps-metric").value;
    const [label, unit] = METRICS[metric];
    const mark = this.markers.find((m) => m.ix === cell.ix && m.iy === cell.iy);
    const text = [
      `${this.map.x.name} ${fmt(p.x)} · ${this.map.y.name} ${fmt(p.y)}`,
      `${label} ${fmt(p.value(metric))}${unit ? " " + unit : ""}`,
      `|λ| ${fmt(p.value("spectral_radius"))} (${p.stable ? "stable" : "unstable"})`,
      `delay margin ${fmt(p.value("delay_margin_s"))} s`,
      p.mode === "FAULT" ? `FAULT: ${p.reason}` : "completes",
    ];
    if (mark) text.push(`measured ${fmt(mark.measured)} (run ${mark.runId})`);
    $("#maps-readout").textContent = text.join(" · ");
  }

  async click(e) {
    const { api, state, explain, bus } = this.ctx;
    const cell = this.cellAt(e.offsetX, e.offsetY);
    if (!cell || !this.map) return;
    if (!state.lease.mine) {
      setStatus("#maps-run-status", "claim control to set gains from the map", "error");
      return;
    }
    const p = this.point(cell);
    if (!p.stable && !window.confirm(`${this.map.x.name} ${fmt(p.x)}, ${this.map.y.name} ${fmt(p.y)} lies outside the stable region (|λ| ${fmt(p.value("spectral_radius"))}). Set these gains anyway? The supervisor still guards the rig.`)) return;
    const gains = { [this.map.x.name]: p.x, [this.map.y.name]: p.y };
    try {
      // the Controller card follows the next state poll (it compares with state.controller)
      if (state.controller?.name === this.request.controller.name) await api.patch("/api/controller/gains", { gains });
      else await api.put("/api/controller", { name: this.request.controller.name, gains: { ...this.request.controller.gains, ...gains } });
      this.chosen = cell;
      setStatus("#maps-run-status", `${this.map.x.name} = ${fmt(p.x)}, ${this.map.y.name} = ${fmt(p.y)} set`);
      bus.emit("poll");
    } catch (err) {
      setStatus("#maps-run-status", `not set: ${explain(err)}`, "error");
    }
    this.draw();
    this.updateButtons();
  }

  updateButtons() {
    const mine = this.ctx.state.lease.mine;
    $("#maps-run").disabled = !(mine && this.chosen && this.map);
  }

  async runHere() {
    const { api, state, explain, bus } = this.ctx;
    if (!this.chosen) return;
    const cell = this.chosen;
    const metric = $("#maps-metric").value;
    const predicted = this.point(cell).value(metric);
    try {
      const want = this.request.reference;
      if (want && JSON.stringify(want) !== JSON.stringify(state.reference)) state.reference = await api.put("/api/reference", want);
      const before = new Set((await api.get("/api/runs", { auth: false })).map((r) => r.id));
      await api.post("/api/run", { duration_s: this.map.duration_s });
      setStatus("#maps-run-status", "running…", "pending");
      bus.emit("poll");
      const run = await this.awaitRun(before);
      const value = measured(run, metric);
      this.markers.push({ ...cell, measured: value, predicted, runId: run.id, status: run.status });
      const [label, unit] = METRICS[metric];
      setStatus("#maps-run-status", `run ${run.id} (${run.status}): ${label} measured ${fmt(value)}, predicted ${fmt(predicted)}${unit ? " " + unit : ""}`);
      bus.emit("runs-changed");
      this.draw();
    } catch (err) {
      setStatus("#maps-run-status", explain(err), "error");
    }
  }

  /** The first run not in `before` once the recorder has closed it (metrics written). */
  async awaitRun(before) {
    const deadline = performance.now() + (this.map.duration_s + 60) * 1000;
    while (performance.now() < deadline) {
      const runs = await this.ctx.api.get("/api/runs", { auth: false });
      const run = runs.find((r) => !before.has(r.id));
      if (run && !["recording", "finishing"].includes(run.status)) return run;
      await new Promise((ok) => setTimeout(ok, RUN_POLL_MS));
    }
    throw new Error("the run did not finish in time");
  }

  /** Every recorded run of the map's controller, at its gains, coloured by its measured metric. */
  async loadOverlay() {
    if (!$("#maps-overlay").checked || !this.map) {
      this.overlay = [];
      this.draw();
      return;
    }
    const runs = await this.ctx.api.get("/api/runs", { auth: false });
    const metric = $("#maps-metric").value;
    const gx = this.map.x.name, gy = this.map.y.name;
    this.overlay = runs
      .filter((r) => r.controller?.name === this.request.controller.name && typeof r.controller?.gains?.[gx] === "number" && typeof r.controller?.gains?.[gy] === "number")
      .map((r) => ({ x: r.controller.gains[gx], y: r.controller.gains[gy], value: measured(r, metric), id: r.id }));
    $("#maps-overlay-note").textContent = `${this.overlay.length} recorded run${this.overlay.length === 1 ? "" : "s"} of ${human(this.request.controller.name)}`;
    this.draw();
  }

  snapshot() {
    return {
      status: this.status,
      job: this.job?.id ?? null,
      chosen: this.chosen,
      markers: this.markers.map((m) => ({ ...m })),
      overlay: this.overlay.map((d) => ({ ...d })),
      size: this.map ? [this.map.x.values.length, this.map.y.values.length] : null,
    };
  }
}
