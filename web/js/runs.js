// Runs panel: the recorded runs (GET /api/runs: RunMeta summaries, oldest first), who ran
// each (its operator, with a filter by operator), how each ended, its cycle and row counts,
// its metrics; the plot of one run from its CSV with the gain and controller changes it
// recorded (GET /api/runs/{id}: events). A checkbox per run selects 2–6 of them for
// "Compare" (announced on the bus as "compare-open" {ids}; overlay.js draws it), and
// "Replay" announces "replay-open" {run_id} (the replay panel listens).

import { LinePlot } from "./chart.js";
import { $, el, human, toast } from "./dom.js";

const REFRESH_MS = 15000;
const FINISHING_RETRY_MS = 500; // metrics are written a moment after a run ends
const ANGLE_COLORS = ["#0550ae", "#1a7f37", "#8250df"];
// GET /api/runs/compare takes 2–6 runs (server/run_compare.py MIN_RUNS, MAX_RUNS).
export const COMPARE_MIN = 2;
export const COMPARE_MAX = 6;
const ALL_OPERATORS = ""; // the filter's value for "every operator"
const NO_OPERATOR = "\u0000none"; // the filter's value for runs recorded without a name

function num(v, digits = 3) {
  return typeof v === "number" && Number.isFinite(v) ? String(parseFloat(v.toPrecision(digits))) : null;
}

// RunMeta.status: "recording", "finishing", then how the run ended (server/recorder.py).
const END_STATES = {
  recording: { text: "recording", cls: "live" },
  finishing: { text: "finishing", cls: "live" },
  complete: { text: "complete", cls: "ok" },
  stopped: { text: "stopped", cls: "ok" },
  faulted: { text: "FAULT", cls: "bad" },
  estopped: { text: "E-STOP", cls: "bad" },
  interrupted: { text: "interrupted", cls: "bad" },
};

/** How a run ended, in words, a class for its colour, and the reason. */
export function endState(run) {
  const state = END_STATES[run.status] || { text: run.status, cls: "live" };
  const reason = run.recording_error || run.end_reason || "";
  return { ...state, reason: state.cls === "live" ? "" : reason };
}

/** The step or tracking metrics and the peak torque; `full` adds the rest (for the caption). */
export function metricsSummary(run, { full = false } = {}) {
  const m = run.metrics || {};
  // The tip's step metrics, as Compare shows them: the hub's measured angle is quantised by
  // the encoder (a 1.57 rad target reads π/2, "0.05 % overshoot" for every law). The hub's
  // only when a run has no tip estimate; the row says which.
  const tip = m.step_tip_angle;
  const step = tip || m.step_hub_angle || {};
  const track = m.tracking_tip_angle || m.tracking_hub_angle || {};
  const parts = [];
  const add = (label, v, unit = "", scale = 1) => {
    const text = num(typeof v === "number" ? v * scale : v);
    if (text !== null) parts.push(`${label} ${text}${unit}`);
  };
  const signal = tip || m.tracking_tip_angle ? "tip" : "hub";
  add(`${signal} rise`, step.rise_time, " s");
  add("OS", step.overshoot, " %"); // analysis.StepMetrics.overshoot: [%] of the move
  add("settle", step.settling_time, " s");
  add("gain", track.gain);
  if (full || !parts.length) add("rms err", m.rms_tracking_error_rad, " rad");
  add("peak τ", m.peak_torque_nm, " N·m");
  if (full) add("peak tip", m.peak_tip_deflection_m, " mm", 1e3);
  return parts.join(" · ") || "–";
}

/** Recorded duration [s] (from the rows, not the duration asked for). */
export function recordedDuration(run) {
  const d = num(run.metrics?.duration_s);
  if (d !== null) return `${d}`;
  const n = run.rows_recorded;
  return typeof n === "number" ? `${n} sample${n === 1 ? "" : "s"}` : "–";
}

const pair = (a, b) => (typeof a === "number" ? `${a} / ${typeof b === "number" ? b : "–"}` : "–");

/** The controller, its starting gains, and each change the run recorded with its time. */
export function runCaption(meta) {
  const gains = (g) =>
    Object.entries(g || {})
      .filter(([, v]) => typeof v === "number")
      .map(([k, v]) => `${k}=${v}`)
      .join(", ");
  const ctrl = meta.controller || {};
  const parts = [`${human(ctrl.name)}${ctrl.gains ? ` (${gains(ctrl.gains)})` : ""}`];
  const changes = [];
  for (const e of meta.events || []) {
    const at = `at ${(e.wall_time - meta.started_at).toFixed(2)} s`;
    if (e.kind === "gains") changes.push(`${gains(e.changed)} ${at}`);
    else if (e.kind === "controller") changes.push(`→ ${human(e.name)} (${gains(e.gains)}) ${at}`);
  }
  if (changes.length) parts.push(`changes: ${changes.join("; ")}`);
  const ref = meta.reference || {};
  parts.push(`${human(ref.kind)}${typeof ref.amplitude === "number" ? ` ${ref.amplitude} rad` : ""}`);
  const end = endState(meta);
  parts.push(`${end.text}${end.reason ? ` (${end.reason})` : ""}`);
  parts.push(metricsSummary(meta, { full: true }));
  return parts.join(" · ");
}

/** CSV text → {column name: Float64Array}; a header cell "name [unit]" names column "name". */
function parseCsv(text) {
  const lines = text.split(/\r?\n/).filter((l) => l && !l.startsWith("#"));
  const header = lines[0].split(",").map((h) => h.trim().replace(/\s*\[.*\]$/, ""));
  const cols = header.map(() => new Float64Array(lines.length - 1));
  for (let i = 1; i < lines.length; i++) {
    const parts = lines[i].split(",");
    for (let j = 0; j < header.length; j++) cols[j][i - 1] = parts[j] === "" ? NaN : Number(parts[j]);
  }
  return Object.fromEntries(header.map((h, j) => [h, cols[j]]));
}

/** Why Compare is disabled for `n` selected runs, or "" when it is enabled. */
export function compareReason(n) {
  if (n === 0) return `select ${COMPARE_MIN}–${COMPARE_MAX} runs to compare`;
  if (n < COMPARE_MIN) return `${n} selected: select at least ${COMPARE_MIN}`;
  if (n > COMPARE_MAX) return `${n} selected: at most ${COMPARE_MAX} can be compared`;
  return "";
}

export class RunsPanel {
  constructor(ctx) {
    this.ctx = ctx;
    this.runs = [];
    this.selected = null;
    this.retry = null;
    this.rows = new Map(); // run id -> {key: its JSON, tr}
    this.checked = new Set(); // run ids ticked for Compare (as numbers)
    this.refused = ""; // why the last tick was refused (a 7th run), until the selection changes
    this.operator = ALL_OPERATORS; // the operator filter
    this.plot = new LinePlot($("#run-plot"), { title: "Run angles", unit: "rad", minSpan: 0.1 });
    $("#runs-refresh").addEventListener("click", () => this.load());
    $("#runs-operator").addEventListener("change", (e) => {
      this.operator = e.target.value;
      this.applyFilter();
    });
    $("#runs-compare").addEventListener("click", () => this.compare());
    $("#runs-clear").addEventListener("click", () => {
      this.checked.clear();
      this.refused = "";
      for (const box of document.querySelectorAll("#runs-body input.run-pick")) box.checked = false;
      this.updateCompare();
    });
    this.updateCompare();
    ctx.bus.on("mode", ({ was }) => was === "RUNNING" && this.load());
    ctx.bus.on("runs-changed", () => this.load());
    setInterval(() => this.load(), REFRESH_MS);
  }

  async load() {
    try {
      this.runs = await this.ctx.api.get("/api/runs", { auth: false });
    } catch (err) {
      $("#runs-status").textContent = this.ctx.explain(err);
      return;
    }
    const runs = [...this.runs].reverse();
    // A row is rebuilt only when its run changed: a button under the pointer stays put.
    const rows = new Map();
    for (const r of runs) {
      const key = JSON.stringify(r);
      const old = this.rows.get(r.id);
      rows.set(r.id, old && old.key === key ? old : { key, tr: this.row(r) });
    }
    this.rows = rows;
    const body = $("#runs-body");
    const wanted = runs.map((r) => rows.get(r.id).tr);
    if (wanted.length !== body.children.length || wanted.some((tr, i) => body.children[i] !== tr)) body.replaceChildren(...wanted);
    // A run that is gone (a new data directory) cannot stay selected.
    for (const id of [...this.checked]) if (!rows.has(id)) this.checked.delete(id);
    this.updateCompare();
    this.fillOperators(runs);
    this.applyFilter();
    // A run just ended: its metrics follow in a moment.
    clearTimeout(this.retry);
    if (runs.some((r) => r.status === "finishing")) this.retry = setTimeout(() => this.load(), FINISHING_RETRY_MS);
  }

  /** The filter's choices: every operator of the runs listed (the choice made is kept). */
  fillOperators(runs) {
    const names = [...new Set(runs.map((r) => r.operator).filter((n) => typeof n === "string" && n))];
    names.sort((a, b) => a.localeCompare(b));
    const anonymous = runs.some((r) => !r.operator);
    const wanted = [[ALL_OPERATORS, "all operators"], ...names.map((n) => [n, n])];
    if (anonymous) wanted.push([NO_OPERATOR, "(no name)"]);
    if (this.operator !== ALL_OPERATORS && !wanted.some(([v]) => v === this.operator)) {
      wanted.push([this.operator, this.operator]); // keep a choice whose runs are gone
    }
    const select = $("#runs-operator");
    const have = [...select.options].map((o) => o.value);
    if (have.length !== wanted.length || wanted.some(([v], i) => have[i] !== v)) {
      select.replaceChildren(...wanted.map(([value, text]) => el("option", { value, textContent: text })));
    }
    select.value = this.operator;
  }

  /** Show only the chosen operator's runs; say how many are shown. */
  applyFilter() {
    let shown = 0;
    for (const { tr } of this.rows.values()) {
      const op = tr.dataset.operator;
      const keep = this.operator === ALL_OPERATORS || (this.operator === NO_OPERATOR ? op === "" : op === this.operator);
      tr.hidden = !keep;
      if (keep) shown += 1;
    }
    const total = this.rows.size;
    const line = $("#runs-status");
    if (!total) line.textContent = "No runs yet — press Run";
    else if (shown === total) line.textContent = `${total} recorded run${total > 1 ? "s" : ""}`;
    else line.textContent = `${shown} of ${total} runs (${this.operator === NO_OPERATOR ? "no name" : this.operator})`;
  }

  /** Compare is enabled for 2–6 selected runs; otherwise the reason is shown beside it, as is
   * `this.refused` (why the last tick was not taken) until the selection changes. */
  updateCompare() {
    const refused = this.refused;
    const n = this.checked.size;
    const reason = compareReason(n);
    const button = $("#runs-compare");
    button.disabled = Boolean(reason);
    button.textContent = n ? `Compare ${n}` : "Compare";
    button.title = reason || `Overlay runs ${this.selectedIds().join(", ")} and compare their metrics`;
    const line = $("#runs-compare-reason");
    line.textContent = refused || reason;
    line.classList.toggle("refused", Boolean(refused));
    $("#runs-clear").hidden = n === 0;
  }

  /** The ticked runs, oldest first. */
  selectedIds() {
    return [...this.checked].sort((a, b) => a - b);
  }

  compare() {
    const ids = this.selectedIds();
    if (compareReason(ids.length)) return;
    this.ctx.bus.emit("compare-open", { ids });
  }

  row(r) {
    const operator = typeof r.operator === "string" ? r.operator : "";
    const tr = el("tr", { dataset: { runId: r.id, status: r.status, operator } });
    if (String(r.id) === String(this.selected)) tr.classList.add("selected");
    const end = endState(r);
    const endCell = el("td", { className: `run-end ${end.cls}`, title: end.reason || "" }, el("b", {}, end.text));
    if (end.reason && end.cls === "bad") endCell.append(el("div", { className: "reason" }, end.reason));
    const pick = el("input", {
      type: "checkbox",
      className: "run-pick",
      checked: this.checked.has(Number(r.id)),
      title: `Select run ${r.id} to compare`,
      ariaLabel: `select run ${r.id}`,
    });
    pick.addEventListener("change", () => {
      if (pick.checked && this.checked.size >= COMPARE_MAX) {
        // A 7th run is refused at the tick, with the reason beside Compare (kept through
        // the list's refreshes until the selection changes).
        pick.checked = false;
        this.refused = `at most ${COMPARE_MAX} runs can be compared: untick one first (run ${r.id} not selected)`;
        this.updateCompare();
        return;
      }
      this.refused = "";
      if (pick.checked) this.checked.add(Number(r.id));
      else this.checked.delete(Number(r.id));
      this.updateCompare();
    });
    pick.addEventListener("dblclick", (e) => e.stopPropagation());
    tr.append(
      el("td", { className: "pick" }, pick),
      el("td", {}, String(r.id)),
      el("td", {}, r.started_at ? new Date(r.started_at * 1000).toLocaleTimeString([], { hour12: false }) : "–"),
      el("td", { className: "operator", title: operator }, operator || "–"),
      // Controller and reference in one cell (the table keeps its width at 1280 px).
      el("td", { className: "law" }, human(r.controller?.name ?? "–"), el("div", { className: "ref" }, human(r.reference?.kind ?? "–"))),
      endCell,
      el("td", { className: "num" }, recordedDuration(r)),
      // Skipped cycles and lost samples are shown in the warning colour: the record has gaps.
      el("td", { className: `num${r.cycles_skipped > 0 ? " warn" : ""}`, dataset: { counter: "cycles" } }, pair(r.cycles_executed, r.cycles_skipped)),
      el("td", { className: `num${r.samples_lost > 0 ? " warn" : ""}`, dataset: { counter: "rows" } }, pair(r.rows_recorded, r.samples_lost)),
      el("td", { className: "metrics" }, el("span", {}, metricsSummary(r))),
    );
    const plot = el("button", { className: "small", textContent: "Plot", type: "button" });
    plot.addEventListener("click", () => this.show(r.id));
    const csv = el("a", {
      className: "button small",
      textContent: "CSV",
      href: `/api/runs/${encodeURIComponent(r.id)}/data.csv`,
      download: r.csv_filename,
    });
    const replay = el("button", { className: "small", textContent: "Replay", type: "button", title: `Replay run ${r.id} in the charts and the 3D view` });
    replay.disabled = r.status === "recording" || r.status === "finishing";
    replay.addEventListener("click", () => this.ctx.bus.emit("replay-open", { run_id: Number(r.id) }));
    tr.append(el("td", { className: "run-actions" }, el("div", {}, plot, csv, replay)));
    tr.addEventListener("dblclick", () => this.show(r.id));
    return tr;
  }

  async show(id) {
    const { api, state, explain } = this.ctx;
    this.selected = id;
    for (const tr of document.querySelectorAll("#runs-body tr")) tr.classList.toggle("selected", tr.dataset.runId === String(id));
    $("#run-plot-title").textContent = `Run ${id}`;
    try {
      const [meta, csvText] = await Promise.all([
        api.get(`/api/runs/${encodeURIComponent(id)}`, { auth: false }),
        fetch(`/api/runs/${encodeURIComponent(id)}/data.csv`).then((r) => {
          if (!r.ok) throw new Error(`CSV: HTTP ${r.status}`);
          return r.text();
        }),
      ]);
      const d = parseCsv(csvText);
      const t0 = d.t && d.t.length ? d.t[0] : 0;
      const t = d.t ? d.t.map((v) => v - t0) : new Float64Array();
      // The angle columns of the schema that the CSV has: the reference dashed under them.
      const angles = state.schema.columns.filter((c) => c.unit === "rad" && c.kind !== "true" && d[c.name]);
      angles.sort((a, b) => Number(b.kind === "command") - Number(a.kind === "command"));
      let k = 0;
      this.plot.setData(
        angles.map((c) =>
          c.kind === "command"
            ? { x: t, y: d[c.name], label: state.schema.label(c.name), color: "#e36209", dash: [8, 5] }
            : { x: t, y: d[c.name], label: state.schema.label(c.name), color: ANGLE_COLORS[k++ % ANGLE_COLORS.length], width: 2.5 - 0.5 * (k - 1) },
        ),
        { xLabel: "t [s]" },
      );
      $("#run-plot-caption").textContent = runCaption(meta);
      $("#run-plot-section").hidden = false;
      this.plot.draw();
    } catch (err) {
      toast(explain(err));
    }
  }
}
