// FlexLink Lab console: wires the REST API, the live stream, the charts and the 3D view.

import { Api, ApiError } from "./api.js";
import { LinePlot, SampleRing, StripChart } from "./chart.js";
import { plainText, resolveRef, SchemaForm, schemaFields } from "./forms.js";
import { FramePacer, VIEW_FPS_MAX } from "./pacer.js";
import { RateWindow } from "./rate.js";
import { LiveStream } from "./stream.js";

const MODES = ["IDLE", "RUNNING", "FAULT", "ESTOP"];
const MAX_SPAN_S = 10;
const MIN_SPAN_S = 0.05;
// Values offered for required reference parameters that have no default (the paper's cases).
const SUGGESTED = { amplitude: 1.57, frequency_hz: 0.318, times: [0, 1, 2], values: [0, 0.5, 0.5] };
const SUGGESTED_BY_KIND = { sine: { amplitude: 0.2617 }, square: { amplitude: 0.2617 }, chirp: { amplitude: 0.2 } };

const $ = (sel) => document.querySelector(sel);

const api = new Api();
const ring = new SampleRing(16384);

const state = {
  mode: "IDLE",
  reason: "",
  controllers: [], // [{name, title, description, schema, defaults}]
  controller: null, // {name, gains}
  reference: null,
  referenceKinds: new Map(), // kind -> {fields, description}
  lease: { holder: null, mine: false },
  model: null,
  torqueLimit: null,
  runs: [],
  selectedRun: null,
  view: { paused: false, span: MAX_SPAN_S, frozen: null, t0: 0, t1: MAX_SPAN_S },
  view3d: true,
};

// Numbers for tests and for the curious (window.flexlab.stats in the console).
const stats = { chartFrames: 0, chartFps: 0, pageFps: 0, stream: null, lastDrawMs: 0, seenModes: {} };
// ?view_fps=N fixes the 3D view's frame-rate cap; without it the cap adapts (see pacer.js).
const viewFpsParam = Number(new URLSearchParams(location.search).get("view_fps"));
const pacer = viewFpsParam > 0
  ? new FramePacer({ fps: Math.min(viewFpsParam, VIEW_FPS_MAX), adaptive: false })
  : new FramePacer();
window.flexlab = {
  state,
  stats,
  pacer,
  ring,
  /** The streamed value of `field` at the first sample with t >= `t` (NaN if none yet). */
  valueAt(field, t) {
    const i = ring.lowerBound(t);
    return i < ring.length && ring.cols.has(field) ? ring.get(field, i) : NaN;
  },
  /** Median time [ms] the four charts took to draw, over the last 240 frames. */
  drawMsMedian() {
    const sorted = [...drawTimes].sort((a, b) => a - b);
    return sorted.length ? sorted[Math.floor(sorted.length / 2)] : NaN;
  },
  /** Largest |value| of `field` over the samples in the ring. */
  maxAbs(field) {
    let m = 0;
    for (let i = 0; i < ring.length; i++) m = Math.max(m, Math.abs(ring.get(field, i)));
    return m;
  },
};

// --- messages ----------------------------------------------------------------------------------
let toastTimer = null;
function toast(message, kind = "error") {
  const el = $("#toast");
  el.textContent = message;
  el.className = `toast show ${kind}`;
  clearTimeout(toastTimer);
  toastTimer = setTimeout(() => (el.className = "toast"), kind === "error" ? 6000 : 2500);
}

function explain(err) {
  if (err instanceof ApiError) {
    if (err.status === 401 || err.status === 403) {
      api.setLease(null);
      setLease(err.holder ?? null, false);
      refreshLease();
    } else if (err.status === 409 && err.holder) {
      refreshLease();
    }
    return err.message;
  }
  return String(err && err.message ? err.message : err);
}

// --- lease ------------------------------------------------------------------------------------
let heartbeatTimer = null;

function leaseHolderFrom(obj) {
  if (!obj) return null;
  if (typeof obj === "string") return obj;
  if (obj.held === false) return null;
  return obj.holder ?? obj.name ?? null;
}

// Who holds the lease comes from GET /api/lease; whether *we* hold it is known from our own
// token: a heartbeat that succeeds proves it, a 401/403 disproves it.
async function refreshLease() {
  let info = null;
  try {
    info = await api.get("/api/lease", { auth: false });
  } catch {
    return;
  }
  const holder = leaseHolderFrom(info);
  if (api.token && holder === null) api.setLease(null);
  const mine = Boolean(api.token) && holder !== null && (state.lease.mine || holder === api.name);
  setLease(holder, mine);
}

function setLease(holder, mine) {
  const changed = state.lease.holder !== holder || state.lease.mine !== mine;
  state.lease = { holder, mine };
  if (!changed && document.body.dataset.leaseInit) return;
  document.body.dataset.leaseInit = "1";
  document.body.classList.toggle("operator", mine);
  document.body.classList.toggle("viewer", !mine);
  document.body.dataset.lease = mine ? "mine" : holder ? "other" : "free";
  const status = $("#lease-status");
  status.replaceChildren();
  const b = document.createElement("b");
  b.textContent = holder || "";
  if (mine) status.append("You operate the rig as ", b);
  else if (holder) status.append("Operated by ", b, " — you are watching");
  else status.append("Nobody operates the rig — claim control to operate");
  $("#lease-claim").hidden = mine;
  $("#lease-name").hidden = mine;
  $("#lease-release").hidden = !mine;
  $("#readonly-note").hidden = mine;
  setControlsEnabled(mine);
  if (mine && !heartbeatTimer) heartbeatTimer = setInterval(heartbeat, 5000);
  if (!mine && heartbeatTimer) {
    clearInterval(heartbeatTimer);
    heartbeatTimer = null;
  }
}

async function claimLease() {
  const name = $("#lease-name").value.trim();
  if (!name) {
    toast("Type your name first, so others see who operates the rig");
    $("#lease-name").focus();
    return;
  }
  try {
    const res = await api.post("/api/lease", { name }, { auth: Boolean(api.token) });
    api.setLease(res.token, name);
    setLease(res.holder ?? name, true);
    toast(`You now operate the rig, ${name}`, "ok");
    await loadAll();
  } catch (err) {
    if (err instanceof ApiError && err.holder) toast(`The rig is operated by ${err.holder}`);
    else toast(explain(err));
    refreshLease();
  }
}

async function releaseLease() {
  try {
    await api.delete("/api/lease");
  } catch (err) {
    if (!(err instanceof ApiError) || ![401, 403, 404].includes(err.status)) {
      toast(explain(err));
      return;
    }
  }
  api.setLease(null);
  setLease(null, false);
  refreshLease();
}

async function heartbeat() {
  if (!api.token) return;
  try {
    const info = await api.post("/api/lease/heartbeat");
    setLease(leaseHolderFrom(info) ?? api.name, true);
  } catch (err) {
    if (err instanceof ApiError && [401, 403, 409].includes(err.status)) {
      api.setLease(null);
      setLease(err.holder ?? null, false);
      toast("Your lease expired or was revoked; claim it again to operate");
    }
  }
}

function setControlsEnabled(on) {
  for (const el of document.querySelectorAll("[data-operator]")) el.disabled = !on;
  if (gainForm) gainForm.setDisabled(!on);
  for (const f of refForms()) f.setDisabled(!on);
}

// --- controller and gains ----------------------------------------------------------------------
let gainForm = null;

function normaliseControllers(raw) {
  const list = Array.isArray(raw) ? raw : Array.isArray(raw?.controllers) ? raw.controllers : Object.entries(raw || {}).map(([name, v]) => ({ name, ...v }));
  return list.map((c) => {
    const schema = c.gains_schema || c.schema || c.gains || {};
    return { name: c.name, title: c.title || c.name, description: plainText(c.description || schema.description), schema, defaults: c.defaults || {} };
  });
}

function renderControllerPicker() {
  const sel = $("#controller-select");
  sel.replaceChildren(
    ...state.controllers.map((c) => {
      const o = document.createElement("option");
      o.value = c.name;
      o.textContent = c.title.replaceAll("_", " ");
      return o;
    }),
  );
}

function showController(name, gains) {
  const c = state.controllers.find((x) => x.name === name);
  if (!c) return;
  $("#controller-select").value = name;
  $("#controller-desc").textContent = c.description;
  if (!gainForm || gainForm.controllerName !== name) {
    const fields = schemaFields(c.schema, c.schema).map((f) => ({ ...f, description: f.description.replace(/\s*\[[^\]]+\]\s*/, " ").trim() }));
    gainForm = new SchemaForm($("#gain-form"), fields, { onChange: onGainChange, idPrefix: "gain" });
    gainForm.controllerName = name;
    gainForm.setDisabled(!state.lease.mine);
  }
  gainForm.setValues(gains || c.defaults);
}

async function onGainChange(name, values) {
  const status = $("#gain-status");
  status.textContent = "applying…";
  status.className = "status pending";
  try {
    const res = await api.patch("/api/controller/gains", { gains: { [name]: values[name] } });
    state.controller = res && res.name ? res : state.controller;
    status.textContent = `${name} = ${values[name]} applied${state.mode === "RUNNING" ? " live" : ""}`;
    status.className = "status ok";
    gainForm.setError(name, "");
  } catch (err) {
    const field = err.field ? String(err.field).split(".").pop() : name;
    if (!gainForm.setError(field, explain(err))) gainForm.setError(name, explain(err));
    status.textContent = `not applied: ${explain(err)}`;
    status.className = "status error";
  }
}

async function onControllerPicked() {
  const name = $("#controller-select").value;
  const c = state.controllers.find((x) => x.name === name);
  try {
    const res = await api.put("/api/controller", { name, gains: c.defaults || {} });
    state.controller = res;
    gainForm = null;
    showController(res.name || name, res.gains);
    $("#gain-status").textContent = `${name.replaceAll("_", " ")} selected`;
    $("#gain-status").className = "status ok";
  } catch (err) {
    toast(explain(err));
    if (state.controller) showController(state.controller.name, state.controller.gains);
  }
}

// --- reference --------------------------------------------------------------------------------
// Two forms: the parameters of the chosen kind, and under "More options" the ones every kind
// shares (offset, start, input shaper).
let refForm = null;
let refMore = null;

const refForms = () => [refForm, refMore].filter(Boolean);

async function loadReferenceKinds() {
  let root = null;
  let schema = null;
  try {
    root = await api.get("/openapi.json", { auth: false });
    const op = root.paths?.["/api/reference"]?.put;
    schema = op?.requestBody?.content?.["application/json"]?.schema;
  } catch {
    root = null;
  }
  if (!schema) return;
  const s = resolveRef(schema, root);
  const variants = s.oneOf || s.anyOf || [];
  for (const v of variants) {
    const vs = resolveRef(v, root);
    const kindProp = resolveRef(vs?.properties?.kind || {}, root);
    const kind = kindProp.const ?? (kindProp.enum ? kindProp.enum[0] : kindProp.default);
    if (!kind) continue;
    state.referenceKinds.set(kind, { fields: schemaFields(vs, root), description: plainText(vs.description) });
  }
  // Parameters every kind has go under "More options".
  const kinds = [...state.referenceKinds.values()];
  state.commonRefFields = new Set(
    kinds.length > 1 ? kinds[0].fields.map((f) => f.name).filter((n) => n !== "kind" && kinds.every((k) => k.fields.some((f) => f.name === n))) : [],
  );
  const sel = $("#reference-kind");
  sel.replaceChildren(
    ...[...state.referenceKinds.keys()].map((k) => {
      const o = document.createElement("option");
      o.value = k;
      o.textContent = k.replaceAll("_", " ");
      return o;
    }),
  );
}

function showReferenceKind(kind, values) {
  const info = state.referenceKinds.get(kind);
  if (!info) return;
  $("#reference-kind").value = kind;
  $("#reference-desc").textContent = info.description;
  const suggested = { ...SUGGESTED, ...(SUGGESTED_BY_KIND[kind] || {}) };
  const fields = info.fields.map((f) => ({
    ...f,
    default: f.default !== undefined ? f.default : suggested[f.name],
    description: f.description.replace(/^\[[^\]]+\]\s*,?\s*/, "").replace(/\s*\[[^\]]+\]/, "").trim(),
  }));
  const common = state.commonRefFields || new Set();
  const onChange = () => markReferenceDirty(true);
  refForm = new SchemaForm($("#reference-form"), fields.filter((f) => !common.has(f.name)), { onChange, idPrefix: "ref" });
  refMore = new SchemaForm($("#reference-form-more"), fields.filter((f) => common.has(f.name)), { onChange, idPrefix: "refmore" });
  for (const f of refForms()) {
    f.setDisabled(!state.lease.mine);
    if (values) f.setValues(values);
  }
}

function markReferenceDirty(dirty) {
  state.referenceDirty = dirty;
  $("#reference-status").textContent = dirty ? "edited — applied on Run or Apply" : "";
  $("#reference-status").className = "status pending";
}

function referenceError(field, message) {
  return refForms().some((f) => f.setError(field, message));
}

async function applyReference() {
  if (!refForm) return false;
  let body;
  try {
    body = Object.assign({}, ...refForms().map((f) => f.values()));
  } catch (err) {
    toast(String(err.message));
    return false;
  }
  body.kind = $("#reference-kind").value;
  try {
    const res = await api.put("/api/reference", body);
    state.reference = res || body;
    state.referenceDirty = false;
    for (const f of refForms()) f.clearErrors();
    $("#reference-status").textContent = `${body.kind.replaceAll("_", " ")} reference applied`;
    $("#reference-status").className = "status ok";
    return true;
  } catch (err) {
    const field = err.field ? String(err.field).split(".").pop() : null;
    if (!field || !referenceError(field, explain(err))) toast(explain(err));
    if (field && refMore && refMore.inputs.has(field)) $("#reference-more").open = true;
    $("#reference-status").textContent = `not applied: ${explain(err)}`;
    $("#reference-status").className = "status error";
    return false;
  }
}

// --- run control ------------------------------------------------------------------------------
async function run() {
  if (!(await applyReference())) return;
  const dur = $("#run-duration").value.trim();
  const body = dur ? { duration_s: Number(dur) } : {};
  try {
    await api.post("/api/run", body);
    // The banner follows the stream: its samples say RUNNING once the loop has started.
  } catch (err) {
    toast(explain(err));
  }
}

async function stop() {
  try {
    await api.post("/api/stop");
  } catch (err) {
    toast(explain(err));
  }
}

async function reset() {
  try {
    await api.post("/api/reset");
    pollState();
  } catch (err) {
    toast(explain(err));
  }
}

async function estop() {
  // Anyone may stop the rig: no lease needed, and it goes out before anything else.
  // The banner shows it at once; stream samples from before the stop must not undo that.
  const sent = api.post("/api/estop", undefined, { auth: Boolean(api.token), timeoutMs: 3000 });
  state.estopShownUntil = performance.now() + 1500;
  setMode("ESTOP", "e-stop pressed here");
  try {
    await sent;
  } catch (err) {
    toast(`E-STOP not confirmed by the server: ${explain(err)}`);
  }
  pollState();
}

function setMode(mode, reason) {
  if (mode === state.mode && reason === state.reason) return;
  const was = state.mode;
  state.mode = mode;
  state.reason = reason || "";
  const banner = $("#mode-banner");
  banner.className = `mode mode-${mode.toLowerCase()}`;
  $("#mode-text").textContent = mode;
  $("#mode-reason").textContent = state.reason;
  document.body.dataset.mode = mode;
  if (was === "RUNNING" && mode !== "RUNNING") setTimeout(loadRuns, 400);
}

// --- state polling ----------------------------------------------------------------------------
async function pollState() {
  try {
    const s = await api.get("/api/state", { auth: false });
    const mode = typeof s.mode === "string" ? s.mode : s.mode?.name ?? s.mode?.mode ?? MODES[s.mode] ?? "IDLE";
    const reason = s.reason ?? s.mode_reason ?? s.mode?.reason ?? s.fault ?? "";
    const text = typeof reason === "string" ? reason : JSON.stringify(reason);
    const holdEstop = state.mode === "ESTOP" && performance.now() < (state.estopShownUntil || 0);
    // The stream's samples carry the mode with less delay than this poll (whose answer may
    // predate a change just made); the poll adds the reason, and the mode only if the stream
    // is down.
    const polled = String(mode).toUpperCase();
    if (!stream.stats.connected && !holdEstop) setMode(polled, text);
    else if (polled === state.mode) setMode(state.mode, text);
    const holder = leaseHolderFrom(s.lease);
    if (holder !== state.lease.holder) refreshLease();
    const ctrl = s.controller;
    if (ctrl && ctrl.name && (!state.controller || ctrl.name !== state.controller.name || JSON.stringify(ctrl.gains) !== JSON.stringify(state.controller.gains))) {
      state.controller = ctrl;
      showController(ctrl.name, ctrl.gains);
    }
    $("#conn").textContent = "server ok";
    $("#conn").className = "conn ok";
  } catch {
    $("#conn").textContent = "server unreachable";
    $("#conn").className = "conn bad";
  }
}

// --- charts -----------------------------------------------------------------------------------
const charts = [];

function buildCharts() {
  const defs = [
    {
      id: "chart-angle",
      title: "Hub angle, tip angle and reference",
      unit: "rad",
      minSpan: 0.2,
      series: [
        { key: "reference", label: "reference", color: "#e36209", width: 2, dash: [8, 5] },
        { key: "hub_angle", label: "hub θ", color: "#0550ae", width: 2.5 },
        { key: "tip_angle", label: "tip", color: "#1a7f37", width: 2 },
      ],
    },
    {
      id: "chart-tip",
      title: "Tip deflection",
      unit: "mm",
      minSpan: 2,
      digits: 2,
      series: [{ key: "tip_deflection", label: "w(L)", color: "#8250df", scale: 1e3, width: 2 }],
    },
    {
      id: "chart-strain",
      title: "Strains",
      unit: "µε",
      minSpan: 20,
      digits: 1,
      series: [
        { key: "strain_0", label: "gauge 1", color: "#cf222e", scale: 1e6 },
        { key: "strain_1", label: "gauge 2", color: "#0969da", scale: 1e6 },
        { key: "strain_2", label: "gauge 3", color: "#1a7f37", scale: 1e6 },
      ],
    },
    {
      id: "chart-torque",
      title: "Torque",
      unit: "N·m",
      minSpan: 0.5,
      digits: 3,
      series: [
        { key: "torque_requested", label: "requested", color: "#bf8700", width: 1.5, dash: [4, 3] },
        { key: "torque", label: "applied", color: "#24292f", width: 2 },
      ],
      fixedRange: () => (state.torqueLimit ? [-1.12 * state.torqueLimit, 1.12 * state.torqueLimit] : null),
      hlines: () =>
        state.torqueLimit
          ? [
              { y: state.torqueLimit, label: `limit +${state.torqueLimit} N·m`, color: "#cf222e" },
              { y: -state.torqueLimit, label: `limit −${state.torqueLimit} N·m`, color: "#cf222e" },
            ]
          : [],
    },
  ];
  for (const d of defs) {
    const canvas = document.getElementById(d.id);
    const chart = new StripChart(canvas, d);
    charts.push(chart);
    attachChartInteraction(chart);
  }
}

function currentWindow() {
  const v = state.view;
  if (v.paused) return [v.frozen, v.t0, v.t1];
  const tEnd = ring.length ? ring.last("t") : v.span;
  return [ring, tEnd - v.span, tEnd];
}

function setPaused(paused) {
  const v = state.view;
  if (paused === v.paused) return;
  if (paused) {
    v.frozen = ring.clone();
    const tEnd = ring.length ? ring.last("t") : v.span;
    v.t1 = tEnd;
    v.t0 = tEnd - v.span;
  } else {
    v.frozen = null;
    for (const c of charts) c.selection = null;
  }
  v.paused = paused;
  $("#pause").textContent = paused ? "▶ Live" : "❚❚ Pause";
  $("#pause").setAttribute("aria-pressed", String(paused));
  document.body.classList.toggle("paused", paused);
}

function zoom(factor, tCenter = null) {
  const v = state.view;
  if (!v.paused) {
    v.span = Math.min(MAX_SPAN_S, Math.max(MIN_SPAN_S, v.span * factor));
  } else {
    const src = v.frozen;
    const lo = src.length ? src.first("t") : 0;
    const hi = src.length ? src.last("t") : MAX_SPAN_S;
    const c = tCenter ?? (v.t0 + v.t1) / 2;
    let span = Math.min(MAX_SPAN_S, hi - lo || MAX_SPAN_S, Math.max(MIN_SPAN_S, (v.t1 - v.t0) * factor));
    let t0 = c - (c - v.t0) * (span / (v.t1 - v.t0));
    t0 = Math.max(lo, Math.min(t0, hi - span));
    v.t0 = t0;
    v.t1 = t0 + span;
  }
  updateSpanLabel();
}

function resetZoom() {
  const v = state.view;
  v.span = MAX_SPAN_S;
  if (v.paused && v.frozen.length) {
    v.t1 = v.frozen.last("t");
    v.t0 = v.t1 - MAX_SPAN_S;
  }
  for (const c of charts) c.selection = null;
  updateSpanLabel();
}

function updateSpanLabel() {
  const v = state.view;
  const span = v.paused ? v.t1 - v.t0 : v.span;
  $("#span-label").textContent = `${span >= 1 ? span.toFixed(1) : span.toFixed(2)} s window`;
}

function attachChartInteraction(chart) {
  const canvas = chart.canvas;
  canvas.addEventListener(
    "wheel",
    (e) => {
      e.preventDefault();
      zoom(e.deltaY > 0 ? 1.25 : 0.8, chart.timeAt(e.clientX));
    },
    { passive: false },
  );
  let dragStart = null;
  canvas.addEventListener("pointerdown", (e) => {
    const t = chart.timeAt(e.clientX);
    if (t === null) return;
    if (!state.view.paused) setPaused(true);
    dragStart = t;
    canvas.setPointerCapture(e.pointerId);
  });
  canvas.addEventListener("pointermove", (e) => {
    const t = chart.timeAt(e.clientX);
    for (const c of charts) c.hoverT = t;
    if (dragStart !== null && t !== null) for (const c of charts) c.selection = [dragStart, t];
  });
  canvas.addEventListener("pointerleave", () => {
    for (const c of charts) c.hoverT = null;
  });
  canvas.addEventListener("pointerup", (e) => {
    const t = chart.timeAt(e.clientX);
    if (dragStart !== null && t !== null && Math.abs(t - dragStart) > 0.02) {
      const v = state.view;
      v.t0 = Math.min(dragStart, t);
      v.t1 = Math.max(dragStart, t);
      updateSpanLabel();
    }
    dragStart = null;
    for (const c of charts) c.selection = null;
  });
  canvas.addEventListener("dblclick", () => {
    resetZoom();
    setPaused(false);
  });
}

// ?fps=N caps the chart frame rate (a weak laptop, or a machine that also runs the rig).
const MAX_FPS = Math.max(1, Number(new URLSearchParams(location.search).get("fps")) || 1000);
const chartRate = new RateWindow();
const pageRate = new RateWindow();
let lastDraw = -Infinity;
const drawTimes = []; // [ms] the charts' own drawing time, last 240 frames
function drawLoop(now) {
  requestAnimationFrame(drawLoop);
  // The page's own frame rate, whatever ?fps= lets the charts draw: what the pacer watches.
  stats.pageFps = pageRate.tick(now);
  if (now - lastDraw < 1000 / MAX_FPS - 2) return;
  lastDraw = now;
  const [src, t0, t1] = currentWindow();
  const start = performance.now();
  for (const c of charts) c.draw(src, t0, t1);
  stats.lastDrawMs = performance.now() - start;
  drawTimes.push(stats.lastDrawMs);
  if (drawTimes.length > 240) drawTimes.shift();
  stats.chartFrames += 1;
  stats.chartFps = chartRate.tick(now);
  updateReadouts();
}

let lastReadout = 0;
function updateReadouts() {
  const now = performance.now();
  if (now - lastReadout < 150) return;
  lastReadout = now;
  const s = stream.stats;
  const capped = state.view3d && pacer.win && pacer.fps < VIEW_FPS_MAX ? ` · 3D ≤ ${pacer.fps} fps` : "";
  $("#stats").textContent = `charts ${stats.chartFps} fps · stream ${s.fps} frames/s${s.lostFrames ? ` · ${s.lostFrames} lost` : ""}${capped}`;
  if (!ring.length) return;
  const deg = (rad) => ((rad * 180) / Math.PI).toFixed(1);
  const hub = ring.last("hub_angle");
  const ref = ring.last("reference");
  $("#ro-hub").textContent = `${hub.toFixed(3)} rad (${deg(hub)}°)`;
  $("#ro-ref").textContent = `${ref.toFixed(3)} rad (${deg(ref)}°)`;
  $("#ro-tip").textContent = `${(ring.last("tip_deflection") * 1e3).toFixed(2)} mm`;
  $("#ro-torque").textContent = `${ring.last("torque").toFixed(3)} N·m`;
  $("#ro-t").textContent = `${ring.last("t").toFixed(2)} s`;
}

// --- 3D view ----------------------------------------------------------------------------------
function setView3d(on) {
  state.view3d = on;
  localStorage.setItem("flexlab.view3d", on ? "on" : "off");
  const frame = $("#viser");
  if (on && frame.getAttribute("src") !== "/viser/") frame.setAttribute("src", "/viser/");
  if (!on) frame.setAttribute("src", "about:blank");
  frame.hidden = !on;
  $("#live").classList.toggle("no-3d", !on);
  $("#view-toggle").textContent = on ? "Hide 3D" : "Show 3D";
}

// --- live stream ------------------------------------------------------------------------------
const wsUrl = `${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/api/stream`;
const stream = new LiveStream(wsUrl, {
  onFrame(frame) {
    if (frame.fields) ring.setFields(frame.fields);
    if (!ring.fields.length) return;
    const rows = frame.samples.map((r) => r.map((v) => (v === null ? NaN : v)));
    ring.push(rows);
    const modeIdx = ring.fields.indexOf("mode");
    if (modeIdx >= 0 && rows.length) {
      for (const r of rows) stats.seenModes[MODES[r[modeIdx]] ?? "?"] = true;
      const m = MODES[rows[rows.length - 1][modeIdx]] ?? "IDLE";
      const holdEstop = state.mode === "ESTOP" && performance.now() < (state.estopShownUntil || 0);
      if (m !== state.mode && !holdEstop) {
        setMode(m, m === state.mode ? state.reason : "");
        pollState();
      }
    }
  },
  onStatus(connected) {
    $("#stream-state").textContent = connected ? "live" : "reconnecting…";
    $("#stream-state").className = connected ? "conn ok" : "conn bad";
  },
});
stats.stream = stream.stats;

// --- runs -------------------------------------------------------------------------------------
let runPlot = null;

function fmt(v, digits = 3) {
  if (v === null || v === undefined) return "–";
  if (typeof v === "number") return Number.isInteger(v) ? String(v) : v.toPrecision(digits);
  return String(v);
}

function runMetricsSummary(run) {
  const m = run.metrics || {};
  const step = m.step_hub_angle || {};
  const parts = [];
  const pick = (label, v, unit = "", scale = 1) => {
    if (typeof v === "number" && Number.isFinite(v)) parts.push(`${label} ${(v * scale).toPrecision(3)}${unit}`);
  };
  pick("rise", step.rise_time_s ?? step.rise_time, " s");
  pick("overshoot", step.overshoot_pct ?? step.overshoot, " %"); // analysis.step_metrics: [%]
  pick("settle", step.settling_time_s ?? step.settling_time, " s");
  pick("peak tip", m.peak_tip_deflection_m, " mm", 1e3);
  pick("peak τ", m.peak_torque_nm, " N·m");
  pick("rms err", m.rms_tracking_error_rad, " rad");
  if (run.mode_after === "FAULT" || run.mode_after === "ESTOP") parts.push(`${run.mode_after}: ${run.end_reason ?? ""}`);
  return parts.join(" · ") || (run.status ? String(run.status) : "–");
}

async function loadRuns() {
  try {
    const raw = await api.get("/api/runs", { auth: false });
    state.runs = Array.isArray(raw) ? raw : raw?.runs || [];
  } catch (err) {
    $("#runs-status").textContent = explain(err);
    return;
  }
  const body = $("#runs-body");
  body.replaceChildren();
  const runs = [...state.runs].reverse();
  $("#runs-status").textContent = runs.length ? `${runs.length} recorded run${runs.length > 1 ? "s" : ""}` : "No runs yet — press Run";
  for (const r of runs) {
    const tr = document.createElement("tr");
    tr.dataset.runId = r.id;
    if (String(r.id) === String(state.selectedRun)) tr.classList.add("selected");
    const started = r.started_at ? new Date(r.started_at * 1000).toLocaleTimeString() : "–";
    const ctrl = r.controller?.name ?? r.controller ?? "–";
    const ref = r.reference?.kind ?? "–";
    const cells = [r.id, started, String(ctrl).replaceAll("_", " "), ref, fmt(r.metrics?.duration_s ?? r.duration_s), runMetricsSummary(r)];
    for (const c of cells) {
      const td = document.createElement("td");
      td.textContent = c;
      tr.append(td);
    }
    const td = document.createElement("td");
    td.className = "run-actions";
    const plot = document.createElement("button");
    plot.textContent = "Plot";
    plot.className = "small";
    plot.addEventListener("click", () => showRun(r.id));
    const a = document.createElement("a");
    a.href = `/api/runs/${encodeURIComponent(r.id)}/data.csv`;
    a.textContent = "CSV";
    a.className = "button small";
    a.setAttribute("download", `run-${r.id}.csv`);
    td.append(plot, a);
    tr.append(td);
    tr.addEventListener("dblclick", () => showRun(r.id));
    body.append(tr);
  }
}

function parseCsv(text) {
  const lines = text.trim().split(/\r?\n/);
  const header = lines[0].split(",").map((h) => h.trim());
  const cols = header.map(() => new Float64Array(lines.length - 1));
  for (let i = 1; i < lines.length; i++) {
    const parts = lines[i].split(",");
    for (let j = 0; j < header.length; j++) cols[j][i - 1] = parts[j] === "" ? NaN : Number(parts[j]);
  }
  return Object.fromEntries(header.map((h, j) => [h, cols[j]]));
}

async function showRun(id) {
  state.selectedRun = id;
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
    runPlot.setData(
      [
        { x: t, y: d.reference, label: "reference", color: "#e36209", dash: [8, 5] },
        { x: t, y: d.hub_angle, label: "hub θ", color: "#0550ae", width: 2.5 },
        { x: t, y: d.tip_angle, label: "tip angle", color: "#1a7f37" },
      ],
      { xLabel: "t [s]" },
    );
    const ctrl = meta.controller?.name ?? meta.controller ?? "";
    const gains = meta.controller?.gains ?? meta.gains ?? {};
    const g = Object.entries(gains)
      .filter(([, v]) => typeof v === "number")
      .map(([k, v]) => `${k}=${v}`)
      .join(", ");
    $("#run-plot-caption").textContent = `${String(ctrl).replaceAll("_", " ")} ${g ? `(${g})` : ""} · ${meta.reference?.kind ?? ""} ${meta.reference?.amplitude !== undefined ? `${meta.reference.amplitude} rad` : ""} · ${runMetricsSummary(meta)}`;
    $("#run-plot-section").hidden = false;
    runPlot.draw();
  } catch (err) {
    toast(explain(err));
  }
}

// --- model ------------------------------------------------------------------------------------
let modePlot = null;

function first(obj, keys) {
  for (const k of keys) if (obj && obj[k] !== undefined && obj[k] !== null) return obj[k];
  return undefined;
}

async function loadModel() {
  let m = {};
  try {
    m = (await api.get("/api/model", { auth: false })) || {};
  } catch (err) {
    $("#model-status").textContent = explain(err);
  }
  // The 3D view knows the same model; it fills what /api/model does not report.
  let viz = {};
  try {
    viz = (await api.get("/api/viz/model", { auth: false })) || {};
  } catch {
    viz = {};
  }
  // The simulated rig (plant) when there is one, else the design model the controllers use.
  const rig = m.plant || m.design_model || {};
  const design = m.design_model || {};
  const params = m.params || viz.params || {};
  state.model = { ...m, viz };
  const tl = first(params, ["torque_limit"]) ?? viz.torque_limit;
  state.torqueLimit = typeof tl === "number" ? tl : null;
  const sysW = rig.system_omegas_rad_s ?? viz.system_omegas_rad_s;
  const cfW = rig.clamped_free_omegas_rad_s ?? viz.clamped_free_omegas_rad_s;
  const sysHz = sysW ? sysW.map((w) => w / (2 * Math.PI)) : null;
  const cfHz = cfW ? cfW.map((w) => w / (2 * Math.PI)) : null;
  const desc = { ...design, n_modes: rig.n_modes ?? m.n_modes, design_modes: design.n_modes };
  const body = $("#freq-body");
  body.replaceChildren();
  const n = Math.max(sysHz?.length || 0, cfHz?.length || 0);
  for (let i = 0; i < n; i++) {
    const tr = document.createElement("tr");
    const cells = [
      `mode ${i + 1}`,
      sysHz?.[i] !== undefined ? sysHz[i].toFixed(2) : "–",
      sysW?.[i] !== undefined ? sysW[i].toFixed(1) : "–",
      cfHz?.[i] !== undefined ? cfHz[i].toFixed(2) : "–",
      cfW?.[i] !== undefined ? cfW[i].toFixed(1) : "–",
    ];
    for (const c of cells) {
      const td = document.createElement("td");
      td.textContent = c;
      tr.append(td);
    }
    body.append(tr);
  }
  const gauges = first(params, ["gauge_positions"]) ?? viz.gauge_positions_m ?? [];
  $("#gauge-positions").textContent = gauges.length ? gauges.map((r, j) => `gauge ${j + 1}: ${(r * 1000).toFixed(1)} mm`).join(" · ") : "–";
  const cond = first(m, ["decoupling_condition_number"]) ?? first(design, ["decoupling_condition_number"]) ?? viz.decoupling_condition_number;
  $("#cond").textContent = typeof cond === "number" ? cond.toFixed(2) : "–";
  const extra = [];
  if (m.backend) extra.push(`${m.backend} rig`);
  if (typeof desc.n_modes === "number") extra.push(`${desc.n_modes} modes simulated`);
  if (typeof desc.design_modes === "number") extra.push(`controllers and 3D view use ${desc.design_modes}`);
  if (typeof params.payload_mass === "number") extra.push(`payload ${params.payload_mass} kg`);
  if (state.torqueLimit) extra.push(`torque limit ${state.torqueLimit} N·m`);
  if (typeof params.beam_length === "number") extra.push(`beam ${params.beam_length} m × ${(params.beam_width * 1000).toFixed(1)} mm × ${(params.beam_thickness * 1000).toFixed(3)} mm`);
  $("#model-summary").textContent = extra.join(" · ");
  const shapes = m.mode_shapes ?? design.mode_shapes ?? viz.mode_shapes;
  if (shapes && Array.isArray(shapes.r) && Array.isArray(shapes.phi)) {
    const colors = ["#0550ae", "#cf222e", "#1a7f37", "#8250df", "#bf8700", "#57606a"];
    modePlot.setData(
      shapes.phi.map((row, i) => ({ x: shapes.r, y: row, label: `φ${i + 1}`, color: colors[i % colors.length] })),
      { xLabel: "r [m]", vlines: gauges.map((r, j) => ({ x: r, label: `G${j + 1}`, color: "#6e7781" })), hlines: [{ y: 0, color: "#9aa3ad", dash: [] }] },
    );
  } else {
    modePlot.message = "mode shapes not reported by the server";
    modePlot.draw();
  }
}

// --- keyboard ---------------------------------------------------------------------------------
function isTextEntry(el) {
  if (!el) return false;
  if (el.tagName === "TEXTAREA") return true;
  return el.tagName === "INPUT" && ["text", "search", "email", "password"].includes(el.type);
}

function onKey(e) {
  if (e.code !== "Space" && e.key !== " ") return;
  if (isTextEntry(e.target)) return;
  // Space must never click a focused button (Run!) — swallow it on both key events.
  e.preventDefault();
  e.stopPropagation();
  if (e.type === "keydown" && !e.repeat) estop();
}

// --- start ------------------------------------------------------------------------------------
async function loadAll() {
  try {
    state.controllers = normaliseControllers(await api.get("/api/controllers", { auth: false }));
    renderControllerPicker();
    const c = await api.get("/api/controller", { auth: false });
    state.controller = c;
    gainForm = null;
    showController(c.name, c.gains);
  } catch (err) {
    toast(explain(err));
  }
  try {
    if (!state.referenceKinds.size) await loadReferenceKinds();
    const r = await api.get("/api/reference", { auth: false });
    state.reference = r;
    if (!state.referenceDirty) showReferenceKind(r.kind, r);
  } catch (err) {
    toast(explain(err));
  }
}

async function main() {
  document.body.classList.add("viewer");
  $("#lease-name").value = api.name;
  $("#estop").addEventListener("click", estop);
  window.addEventListener("keydown", onKey, true);
  window.addEventListener("keyup", onKey, true);
  $("#lease-claim").addEventListener("click", claimLease);
  $("#lease-name").addEventListener("keydown", (e) => e.key === "Enter" && claimLease());
  $("#lease-release").addEventListener("click", releaseLease);
  $("#controller-select").addEventListener("change", onControllerPicked);
  $("#reference-kind").addEventListener("change", () => {
    const kind = $("#reference-kind").value;
    showReferenceKind(kind, state.reference?.kind === kind ? state.reference : null);
    markReferenceDirty(true);
  });
  $("#reference-apply").addEventListener("click", applyReference);
  $("#run").addEventListener("click", run);
  $("#stop").addEventListener("click", stop);
  $("#reset").addEventListener("click", reset);
  $("#pause").addEventListener("click", () => setPaused(!state.view.paused));
  $("#zoom-in").addEventListener("click", () => zoom(0.5));
  $("#zoom-out").addEventListener("click", () => zoom(2));
  $("#zoom-reset").addEventListener("click", resetZoom);
  $("#runs-refresh").addEventListener("click", loadRuns);
  $("#view-toggle").addEventListener("click", () => setView3d(!state.view3d));
  // Pace the 3D view from its first frame on (its client reads requestAnimationFrame per call).
  $("#viser").addEventListener("load", (e) => {
    if (e.target.getAttribute("src") !== "about:blank") pacer.attach(e.target.contentWindow);
  });
  buildCharts();
  runPlot = new LinePlot($("#run-plot"), { title: "Hub and tip angle against the reference", unit: "rad", minSpan: 0.1 });
  modePlot = new LinePlot($("#mode-plot"), { title: "Clamped-free mode shapes φᵢ(r)", unit: "φ(L) = ±1", xLabel: "r [m]" });
  updateSpanLabel();
  setLease(null, false);
  stream.start();
  requestAnimationFrame(drawLoop);
  await refreshLease();
  await Promise.all([loadAll(), loadModel(), loadRuns(), pollState()]);
  setInterval(pollState, 1000);
  setInterval(() => {
    if (state.view3d && pacer.win && !document.hidden) pacer.adapt(stats.pageFps);
  }, 1000);
  setInterval(refreshLease, 3000);
  setInterval(loadRuns, 15000);
  window.addEventListener("resize", () => {
    if (runPlot.series.length) runPlot.draw();
    modePlot.draw();
  });
  document.body.dataset.ready = "1";
  // The 3D view last: its client is the heaviest part of the page to start.
  setView3d(localStorage.getItem("flexlab.view3d") !== "off");
}

main();
