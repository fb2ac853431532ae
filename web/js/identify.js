// Identify panel: POST /api/identify (a sim copy of the rig by default), poll the job, then a
// Bode plot of Ĝ with coherence and the fitted model over it, a table of the modes with their
// 95 % intervals, and "Adopt": fit the rig to the modes and recompute the laws' margins.

import { $, el, setStatus } from "./dom.js";

const POLL_MS = 500; // a job runs for seconds; its progress is read this often

/** "value ± err" with the error to 2 significant digits and the value to the same place. */
function pm(value, err) {
  const places = err > 0 ? Math.min(10, Math.max(0, 1 - Math.floor(Math.log10(err)))) : 4;
  return `${value.toFixed(places)} ± ${err.toFixed(places)}`;
}

export class IdentifyPanel {
  constructor(ctx) {
    this.ctx = ctx;
    this.job = null;
    this.result = null;
    $("#identify-run").addEventListener("click", () => this.start());
    $("#identify-adopt").addEventListener("click", () => this.adopt());
    $("#identify-output").addEventListener("change", () => this.draw());
  }

  async start() {
    const { api, explain } = this.ctx;
    const body = { seed: Number($("#identify-seed").value) || 0 };
    const payload = Number($("#identify-payload").value);
    if (payload > 0) body.model = { payload_mass: payload };
    $("#identify-adopt").disabled = true;
    try {
      this.job = await api.post("/api/identify", body, { auth: false });
    } catch (err) {
      setStatus("#identify-status", explain(err), "error");
      return;
    }
    this.poll();
  }

  async poll() {
    const { api, explain } = this.ctx;
    let job;
    try {
      job = await api.get(`/api/identify/${this.job.id}`, { auth: false });
    } catch (err) {
      setStatus("#identify-status", explain(err), "error");
      return;
    }
    this.job = job;
    if (job.status === "failed") {
      setStatus("#identify-status", job.error?.message || "failed", "error");
    } else if (job.status !== "done") {
      setStatus("#identify-status", `${job.stage}… ${Math.round(100 * job.progress)} %`, "pending");
      setTimeout(() => this.poll(), POLL_MS);
    } else {
      this.result = job.result;
      setStatus("#identify-status", `done: ${job.result.fit.modes.length} modes, χ²/dof ${job.result.fit.chi2_reduced.toFixed(2)}`);
      this.fillOutputs();
      this.table();
      this.draw();
      $("#identify-adopt").disabled = false;
    }
  }

  fillOutputs() {
    const sel = $("#identify-output");
    const keep = sel.value;
    sel.replaceChildren(...this.result.frf.outputs.map((o) => el("option", { value: o }, o)));
    if (this.result.frf.outputs.includes(keep)) sel.value = keep;
    else sel.value = this.result.frf.outputs[1] || this.result.frf.outputs[0];
  }

  table() {
    const rows = this.result.fit.modes.map((m, i) => {
      const c = this.result.comparison[i] || {};
      return el(
        "tr",
        {},
        el("td", {}, `mode ${i + 1}`),
        el("td", {}, pm(m.frequency_hz, m.frequency_pm95_hz)),
        el("td", {}, pm(m.zeta, m.zeta_pm95)),
        el("td", {}, c.omega_design === undefined ? "–" : (c.omega_design / (2 * Math.PI)).toFixed(4)),
        el("td", {}, c.design_in_ci95 ? "yes" : "no"),
      );
    });
    $("#identify-modes").replaceChildren(...rows);
  }

  draw() {
    const canvas = $("#identify-bode");
    if (!this.result) return;
    const j = this.result.frf.outputs.indexOf($("#identify-output").value);
    const frf = this.result.frf;
    const fit = this.result.fitted;
    const dpr = window.devicePixelRatio || 1;
    const w = canvas.clientWidth;
    const h = canvas.clientHeight;
    canvas.width = w * dpr;
    canvas.height = h * dpr;
    const g = canvas.getContext("2d");
    g.scale(dpr, dpr);
    g.clearRect(0, 0, w, h);
    const f = frf.frequencies_hz;
    const pad = 42;
    const magH = (h - 30) * 0.72;
    const lx = (v) => pad + ((Math.log10(v) - Math.log10(f[0])) / (Math.log10(f[f.length - 1]) - Math.log10(f[0]))) * (w - pad - 8);
    const mags = frf.magnitude[j].filter((v) => v > 0);
    const lo = Math.log10(Math.min(...mags));
    const hi = Math.log10(Math.max(...mags));
    const ly = (v) => 8 + (1 - (Math.log10(Math.max(v, 1e-30)) - lo) / (hi - lo || 1)) * (magH - 8);
    const cy = (c) => magH + 18 + (1 - c) * (h - magH - 26);
    g.strokeStyle = "#d0d7de";
    g.strokeRect(pad, 8, w - pad - 8, magH - 8);
    g.strokeRect(pad, magH + 18, w - pad - 8, h - magH - 26);
    g.fillStyle = "#0550ae";
    f.forEach((fk, k) => g.fillRect(lx(fk) - 1, ly(frf.magnitude[j][k]) - 1, 2, 2));
    g.strokeStyle = "#cf222e";
    g.beginPath();
    fit.dense_frequencies_hz.forEach((fk, k) => {
      const y = ly(fit.dense_magnitude[j][k]);
      if (k) g.lineTo(lx(fk), y);
      else g.moveTo(lx(fk), y);
    });
    g.stroke();
    g.strokeStyle = "#1a7f37";
    g.beginPath();
    f.forEach((fk, k) => (k ? g.lineTo(lx(fk), cy(frf.coherence[j][k])) : g.moveTo(lx(fk), cy(frf.coherence[j][k]))));
    g.stroke();
    g.fillStyle = "#57606a";
    g.font = "11px sans-serif";
    g.fillText(`|G| [${frf.units[frf.outputs[j]] || ""}] · dots: Ĝ, line: fit`, pad + 4, 20);
    g.fillText("coherence γ² (0…1)", pad + 4, magH + 30);
    for (const tick of [2, 5, 10, 20, 50]) {
      if (tick < f[0] || tick > f[f.length - 1]) continue;
      g.fillText(`${tick} Hz`, lx(tick) - 10, h - 2);
    }
  }

  async adopt() {
    const { api, explain, state } = this.ctx;
    setStatus("#identify-status", "adopting: fitting the rig, redesigning, margins…", "pending");
    let out;
    try {
      out = await api.post(`/api/identify/${this.job.id}/adopt`, { apply: Boolean(state.lease?.mine) }, { timeoutMs: 120000 });
    } catch (err) {
      setStatus("#identify-status", explain(err), "error");
      return;
    }
    const fitted = Object.entries(out.adopted.fitted).map(([k, v]) => `${k} ${Number(v).toPrecision(4)}`);
    setStatus("#identify-status", `adopted: ${fitted.join(", ")}${out.applied ? " (now the design model)" : ""}`);
    const rows = Object.keys(out.margins_after).map((law) => {
      const b = out.margins_before[law];
      const a = out.margins_after[law];
      const fmt = (m) => `ρ ${m.spectral_radius.toFixed(5)}${m.stable ? "" : " unstable"}`;
      return el("tr", {}, el("td", {}, law), el("td", {}, fmt(b)), el("td", {}, fmt(a)));
    });
    $("#identify-margins").replaceChildren(...rows);
  }
}
