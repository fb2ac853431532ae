// Overlay panel: 2–6 recorded runs on shared axes (hub angle, tip angle, tip deflection,
// torque), time-aligned at the run start or at the reference step, and below them the
// side-by-side metrics table of GET /api/runs/compare.
//
// Opened by "compare-open" {ids} on the bus (the Runs panel's Compare button). The traces come
// from GET /api/runs/{id}/envelope (min/max per pixel column, or the rows themselves when a
// run has no more than two per pixel): a 600 s run costs the page a few thousand numbers per
// signal, never its CSV.

import { LinePlot } from "./chart.js";
import { $, el, human } from "./dom.js";

/** One colour per run (up to 6), distinct on a projector and for common colour blindness. */
export const RUN_COLORS = ["#0550ae", "#cf222e", "#1a7f37", "#8250df", "#bf8700", "#1b7c83"];

/** The charts: envelope column, title, unit shown, scale from the column's SI unit. */
export const OVERLAY_SIGNALS = [
  { key: "hub_angle", canvas: "#overlay-hub", title: "Hub angle θ", unit: "rad", scale: 1, reference: true, minSpan: 0.1 },
  { key: "tip_angle", canvas: "#overlay-tip", title: "Tip angle", unit: "rad", scale: 1, reference: true, minSpan: 0.1 },
  { key: "tip_deflection", canvas: "#overlay-deflection", title: "Tip deflection ŵ(L)", unit: "mm", scale: 1e3, minSpan: 1 },
  { key: "torque", canvas: "#overlay-torque", title: "Torque", unit: "N·m", scale: 1, minSpan: 0.1 },
];

// Reference kinds with a step whose time is the reference's `start` (as server/plots.py).
const STEP_KINDS = new Set(["step", "square", "trapezoid", "minimum_jerk"]);
// Pixel columns asked of the envelope endpoint: at least PX_MIN, so that a run of up to
// 2·PX_MIN rows (2 s at 1 kHz) comes back as its rows, at full resolution; a longer one as
// min/max per column (a 600 s run: ~2000 points per signal, never its 600,000 rows).
const PX_MIN = 1000;
const PX_MAX = 4000;
const LEGEND_GAINS = 5; // gains named in a legend entry (all of them in its tooltip and the table)

/** A number for the table: 4 significant digits, "–" for none. */
export function fmt(v, scale = 1) {
  if (typeof v !== "number" || !Number.isFinite(v)) return "–";
  return String(parseFloat((v * scale).toPrecision(4)));
}

const gainValue = (v) => (typeof v === "number" ? String(parseFloat(v.toPrecision(4))) : String(v));

/** "kp=3 kv=1.2 g=1": numeric gains (not the observer's noise settings); the ones that differ
 * between the runs compared first. */
export function legendGains(gains, differing = new Set()) {
  const keys = Object.keys(gains || {}).filter((k) => typeof gains[k] === "number" && !/noise/.test(k));
  keys.sort((a, b) => Number(differing.has(b)) - Number(differing.has(a)));
  return keys.map((k) => `${k}=${gainValue(gains[k])}`);
}

/** The gains whose values are not the same in every run compared. */
export function differingGains(entries) {
  const keys = new Set(entries.flatMap((e) => Object.keys(e.gains || {})));
  return new Set([...keys].filter((k) => new Set(entries.map((e) => JSON.stringify(e.gains?.[k] ?? null))).size > 1));
}

/** [s from the run's first row] of the reference's step, 0 when it has none. */
export function stepTime(reference) {
  if (!reference || !STEP_KINDS.has(reference.kind)) return 0;
  return typeof reference.start === "number" && Number.isFinite(reference.start) ? reference.start : 0;
}

/** An envelope's trace of `column` as x–y arrays, shifted by `shift` [s] and scaled: the
 * rows themselves, or per pixel column its min at the first sample time and its max at the
 * last (the zig-zag looks like the full trace). */
export function envelopeTrace(env, column, { shift = 0, scale = 1 } = {}) {
  const c = env.columns[column];
  const val = (v) => (typeof v === "number" ? v * scale : NaN);
  if (!env.decimated) {
    const n = env.t.length;
    const x = new Float64Array(n);
    const y = new Float64Array(n);
    for (let i = 0; i < n; i++) {
      x[i] = env.t[i] - shift;
      y[i] = val(c.values[i]);
    }
    return { x, y };
  }
  const n = env.t.length;
  const x = new Float64Array(2 * n);
  const y = new Float64Array(2 * n);
  for (let i = 0; i < n; i++) {
    const t1 = typeof env.t_end?.[i] === "number" ? env.t_end[i] : env.t[i];
    x[2 * i] = env.t[i] - shift;
    x[2 * i + 1] = t1 - shift;
    y[2 * i] = val(c.min[i]);
    y[2 * i + 1] = val(c.max[i]);
  }
  return { x, y };
}

function referenceText(ref) {
  if (!ref) return "–";
  const parts = [human(ref.kind)];
  if (typeof ref.amplitude === "number") parts.push(`${gainValue(ref.amplitude)} rad`);
  if (typeof ref.frequency_hz === "number") parts.push(`at ${gainValue(ref.frequency_hz)} Hz`);
  if (typeof ref.offset === "number" && ref.offset) parts.push(`offset ${gainValue(ref.offset)} rad`);
  if (STEP_KINDS.has(ref.kind)) parts.push(`at t = ${gainValue(stepTime(ref))} s`);
  if (ref.shaper && ref.shaper !== "none") parts.push(`shaper ${ref.shaper}`);
  return parts.join(" ");
}

function rigText(rig) {
  if (!rig) return "–";
  const parts = [];
  if (rig.name) parts.push(rig.name);
  if (rig.backend) parts.push(`${rig.backend}${rig.realtime ? " (real time)" : ""}`);
  if (typeof rig.n_modes === "number") parts.push(`${rig.n_modes} modes`);
  if (typeof rig.actuator_delay_s === "number") parts.push(`delay ${gainValue(rig.actuator_delay_s * 1e3)} ms`);
  if (typeof rig.payload_mass_kg === "number") parts.push(`payload ${gainValue(rig.payload_mass_kg)} kg`);
  if (typeof rig.gauge_noise_v === "number") parts.push(`gauge noise ${gainValue(rig.gauge_noise_v)} V`);
  if (typeof rig.rate_hz === "number") parts.push(`${gainValue(rig.rate_hz)} Hz`);
  return parts.join(", ") || "–";
}

// Table rows whose unit is shown scaled (the server's values are SI).
const DISPLAY_UNITS = { m: { unit: "mm", scale: 1e3 }, "N m": { unit: "N·m", scale: 1 } };

export class OverlayPanel {
  constructor(ctx) {
    this.ctx = ctx;
    this.card = $("#overlay-card");
    this.ids = [];
    this.table = null; // GET /api/runs/compare's answer
    this.envelopes = []; // one per run, in the order of ids
    this.align = "start";
    this.seq = 0;
    this.drawn = {}; // signal key -> the series last handed to its chart (see snapshot)
    this.charts = OVERLAY_SIGNALS.map(
      (s) => new LinePlot($(s.canvas), { title: s.title, unit: s.unit, minSpan: s.minSpan, margin: { left: 56 } }),
    );
    ctx.bus.on("compare-open", ({ ids }) => this.open(ids));
    $("#overlay-close").addEventListener("click", () => this.close());
    for (const radio of document.querySelectorAll("input[name='overlay-align']")) {
      radio.addEventListener("change", () => {
        if (radio.checked) this.setAlign(radio.value);
      });
    }
    window.addEventListener("resize", () => !this.card.hidden && this.draw());
  }

  /** Fetch the table and the envelopes of `ids` and show them. */
  async open(ids) {
    const seq = ++this.seq;
    this.ids = [...ids];
    this.card.hidden = false;
    this.card.dataset.state = "loading";
    this.card.dataset.ids = this.ids.join(",");
    $("#overlay-title").textContent = `Compare runs ${this.ids.join(", ")}`;
    $("#overlay-status").textContent = "loading…";
    this.updateLinks();
    const { api, explain } = this.ctx;
    // One pixel column per CSS pixel of a chart (the charts share one width).
    const width = this.charts[0].canvas.getBoundingClientRect().width || 600;
    const px = Math.max(PX_MIN, Math.min(PX_MAX, Math.round(width * Math.min(window.devicePixelRatio || 1, 2))));
    const columns = [...OVERLAY_SIGNALS.map((s) => s.key), "reference"].join(",");
    const q = (id) => `/api/runs/${encodeURIComponent(id)}/envelope?columns=${columns}&px=${px}`;
    try {
      const [table, ...envelopes] = await Promise.all([
        api.get(`/api/runs/compare?ids=${this.ids.join(",")}`, { auth: false, timeoutMs: 30000 }),
        ...this.ids.map((id) => api.get(q(id), { auth: false, timeoutMs: 30000 })),
      ]);
      if (seq !== this.seq) return; // a newer Compare (or Close) came first
      this.table = table;
      this.envelopes = envelopes;
    } catch (err) {
      if (seq !== this.seq) return;
      this.card.dataset.state = "error";
      $("#overlay-status").textContent = explain(err);
      return;
    }
    this.renderLegend();
    this.renderTable();
    this.draw();
    const rows = this.envelopes.reduce((n, e) => n + (e.n_rows || 0), 0);
    const points = this.envelopes.reduce((n, e) => n + e.t.length * (e.decimated ? 2 : 1), 0);
    $("#overlay-status").textContent = `${rows.toLocaleString()} rows drawn as ${points.toLocaleString()} points per signal`;
    this.card.dataset.state = "ready";
    this.card.dataset.align = this.align;
    this.card.scrollIntoView({ block: "start", behavior: "instant" });
  }

  close() {
    this.seq += 1;
    this.card.hidden = true;
    this.card.dataset.state = "closed";
    this.table = null;
    this.envelopes = [];
    this.drawn = {};
  }

  setAlign(align) {
    this.align = align === "step" ? "step" : "start";
    for (const radio of document.querySelectorAll("input[name='overlay-align']")) radio.checked = radio.value === this.align;
    this.updateLinks();
    this.card.dataset.align = this.align;
    if (this.table) this.draw();
  }

  updateLinks() {
    const ids = this.ids.join(",");
    $("#overlay-png").href = `/api/runs/compare.png?ids=${ids}&align=${this.align}`;
    for (const format of ["csv", "mcap", "mat"]) {
      $(`#overlay-zip-${format}`).href = `/api/runs/export.zip?ids=${ids}&format=${format}`;
    }
  }

  /** The table's entry of each run, in the order of ids. */
  entries() {
    const byId = new Map((this.table?.runs || []).map((r) => [Number(r.id), r]));
    return this.ids.map((id) => byId.get(Number(id)) || { id, gains: {} });
  }

  /** What a run's legend entry says: run, controller and gains. */
  legendText(entry, differing) {
    const gains = legendGains(entry.gains, differing);
    const shown = gains.slice(0, LEGEND_GAINS).join(" ");
    const more = gains.length > LEGEND_GAINS ? " …" : "";
    return {
      text: `run ${entry.id} · ${human(entry.controller || "?")}${shown ? ` · ${shown}${more}` : ""}`,
      full: `run ${entry.id} · ${human(entry.controller || "?")} · ${gains.join(" ")}`,
    };
  }

  renderLegend() {
    const entries = this.entries();
    const differing = differingGains(entries);
    const items = entries.map((e, k) => {
      const { text, full } = this.legendText(e, differing);
      return el(
        "li",
        { title: full, dataset: { runId: e.id } },
        el("span", { className: "swatch", style: `background:${RUN_COLORS[k % RUN_COLORS.length]}` }),
        text,
      );
    });
    items.push(el("li", { className: "note" }, el("span", { className: "swatch dashed" }), "each run's reference (angles)"));
    $("#overlay-legend").replaceChildren(...items);
  }

  /** The four charts from the envelopes, at the alignment chosen. */
  draw() {
    if (!this.table) return;
    const entries = this.entries();
    OVERLAY_SIGNALS.forEach((sig, j) => {
      const series = [];
      this.envelopes.forEach((env, k) => {
        if (!env.columns?.[sig.key]) return;
        const shift = this.align === "step" ? stepTime(entries[k].reference) : 0;
        const color = RUN_COLORS[k % RUN_COLORS.length];
        const { x, y } = envelopeTrace(env, sig.key, { shift, scale: sig.scale });
        series.push({ x, y, label: `run ${env.run_id}`, color, width: 1.8, runId: env.run_id, kind: "run" });
        if (sig.reference && env.columns.reference) {
          const ref = envelopeTrace(env, "reference", { shift });
          series.push({ ...ref, label: `reference of run ${env.run_id}`, color, dash: [6, 4], width: 1, legend: false, runId: env.run_id, kind: "reference" });
        }
      });
      // Runs first in the legend order; references drawn under them.
      series.sort((a, b) => Number(a.kind === "run") - Number(b.kind === "run"));
      this.drawn[sig.key] = series;
      this.charts[j].setData(series, {
        xLabel: this.align === "step" ? "t from the reference step [s]" : "t from run start [s]",
        vlines: this.align === "step" ? [{ x: 0, label: "step" }] : [],
      });
    });
  }

  /** What is on screen, for tests (window.flexlab.overlay()): the state, the alignment, the
   * legend's entries, each run's shift [s] and whether its envelope was decimated, and every
   * plotted series as plain arrays (x [s] as drawn, y in the chart's unit). */
  snapshot() {
    const entries = this.entries();
    const series = Object.fromEntries(
      Object.entries(this.drawn).map(([key, list]) => [
        key,
        list.map((s) => ({ runId: s.runId, kind: s.kind, label: s.label, color: s.color, x: Array.from(s.x), y: Array.from(s.y) })),
      ]),
    );
    return {
      state: this.card.dataset.state || "closed",
      ids: [...this.ids],
      align: this.align,
      legend: [...document.querySelectorAll("#overlay-legend li[data-run-id]")].map((li) => ({ runId: Number(li.dataset.runId), text: li.textContent })),
      runs: this.envelopes.map((env, k) => ({
        id: env.run_id,
        decimated: env.decimated,
        nRows: env.n_rows,
        px: env.px,
        shift: this.align === "step" ? stepTime(entries[k]?.reference) : 0,
      })),
      units: Object.fromEntries(OVERLAY_SIGNALS.map((s) => [s.key, s.unit])),
      series,
    };
  }

  renderTable() {
    const entries = this.entries();
    const differing = differingGains(entries);
    const head = el(
      "tr",
      {},
      el("th", { scope: "col" }, ""),
      ...entries.map((e, k) =>
        el("th", { scope: "col", dataset: { runId: e.id } }, el("span", { className: "swatch", style: `background:${RUN_COLORS[k % RUN_COLORS.length]}` }), `run ${e.id}`),
      ),
    );
    const row = (key, label, cells, cls = "") =>
      el("tr", { dataset: { key }, className: cls }, el("th", { scope: "row" }, label), ...cells.map((c, k) => el("td", { dataset: { runId: entries[k].id } }, c)));
    const gainsText = (g) =>
      Object.entries(g || {})
        .map(([k, v]) => (differing.has(k) ? el("b", {}, `${k}=${gainValue(v)}`) : `${k}=${gainValue(v)}`))
        .flatMap((node, i) => (i ? [", ", node] : [node]));
    const body = [
      row("operator", "operator", entries.map((e) => e.operator || "–")),
      row("controller", "controller", entries.map((e) => human(e.controller || "–"))),
      row("gains", "gains", entries.map((e) => el("span", { className: "gains" }, ...gainsText(e.gains))), "gains"),
      row(
        "gain_changes",
        "gain changes",
        entries.map((e) => {
          const n = (e.gain_changes || []).length;
          const at = (e.gain_changes || []).map((c) => (typeof c.t_s === "number" ? `${gainValue(c.t_s)} s` : "?")).join(", ");
          return n ? `${n} (at ${at})` : "none";
        }),
      ),
      row("reference", "reference", entries.map((e) => referenceText(e.reference))),
      row("status", "ended", entries.map((e) => e.status || "–")),
    ];
    for (const r of this.table.rows || []) {
      const shown = DISPLAY_UNITS[r.unit] || { unit: r.unit, scale: 1 };
      const cells = r.values.map((v, k) => {
        const settled = entries[k].metrics?.settled;
        if (r.key === "settling_time_s" && v === null && settled === false) return el("span", { className: "warn" }, "not settled");
        return fmt(v, shown.scale);
      });
      body.push(row(r.key, `${r.label} [${shown.unit}]`, cells, "metric"));
    }
    body.push(row("rig", "rig", entries.map((e) => rigText(e.rig))));
    for (const [key, values] of Object.entries(this.table.rig_differences || {})) {
      body.push(row(`rig:${key}`, `rig: ${key}`, values.map((v) => (v === null || v === undefined ? "–" : typeof v === "number" ? gainValue(v) : JSON.stringify(v))), "rig-diff"));
    }
    $("#overlay-table").replaceChildren(el("thead", {}, head), el("tbody", {}, ...body));
    const defs = this.table.definitions || {};
    $("#overlay-notes").textContent = defs.window ? `Metrics over the ${defs.window}; settling: ${defs.settling_time_s || "2 % band"}.` : "";
  }
}
