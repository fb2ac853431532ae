// Model panel: natural frequencies, gauges, the decoupling matrix and the mode shapes.
//
// GET /api/model (ModelOut): params (FlexLinkParams, SI), plant (the simulated rig's
// describe(), sim backend only), design_model (what the controllers assume). GET
// /api/viz/model: mode shapes φᵢ(r) and the decoupling condition number of the model the 3D
// view draws (503 when the server runs without the 3D view).

import { LinePlot } from "./chart.js";
import { $, el } from "./dom.js";

const COLORS = ["#0550ae", "#cf222e", "#1a7f37", "#8250df", "#bf8700", "#57606a"];
const hz = (w) => w / (2 * Math.PI);

export class ModelPanel {
  constructor(ctx) {
    this.ctx = ctx;
    this.plot = new LinePlot($("#mode-plot"), { title: "Clamped-free mode shapes φᵢ(r)", unit: "φ(L) = ±1", xLabel: "r [m]" });
  }

  async load() {
    const { api, state, explain } = this.ctx;
    let m;
    try {
      m = await api.get("/api/model", { auth: false });
    } catch (err) {
      $("#model-status").textContent = explain(err);
      return;
    }
    const p = m.params;
    state.torqueLimit = p.torque_limit;
    // The simulated rig when there is one, else the design model.
    const rig = m.plant || m.design_model;
    const sys = rig.system_omegas_rad_s;
    const cf = rig.clamped_free_omegas_rad_s;
    const n = Math.max(sys.length, cf.length);
    const cell = (v, f, d) => el("td", {}, v === undefined ? "–" : f(v).toFixed(d));
    $("#freq-body").replaceChildren(
      ...Array.from({ length: n }, (_, i) =>
        el("tr", {}, el("td", {}, `mode ${i + 1}`), cell(sys[i], hz, 2), cell(sys[i], (w) => w, 1), cell(cf[i], hz, 2), cell(cf[i], (w) => w, 1)),
      ),
    );
    const gauges = p.gauge_positions;
    $("#gauge-positions").textContent = gauges.map((r, j) => `gauge ${j + 1}: ${(r * 1000).toFixed(1)} mm`).join(" · ");
    const summary = [`${m.backend} rig`, `${rig.n_modes} modes simulated`, `controllers use ${m.design_model.n_modes}`];
    if (p.payload_mass) summary.push(`payload ${p.payload_mass} kg`);
    summary.push(`torque limit ${p.torque_limit} N·m`);
    summary.push(`beam ${p.beam_length} m × ${(p.beam_width * 1000).toFixed(1)} mm × ${(p.beam_thickness * 1000).toFixed(3)} mm`);
    $("#model-summary").textContent = summary.join(" · ");
    await this.loadShapes(gauges);
  }

  async loadShapes(gauges) {
    let viz;
    try {
      viz = await this.ctx.api.get("/api/viz/model", { auth: false });
    } catch {
      $("#cond").textContent = "–";
      this.plot.message = "mode shapes come with the 3D view, which this server runs without";
      this.plot.draw();
      return;
    }
    const cond = viz.decoupling_condition_number;
    $("#cond").textContent = typeof cond === "number" ? cond.toFixed(2) : "singular";
    const { r, phi } = viz.mode_shapes;
    this.plot.setData(
      phi.map((row, i) => ({ x: r, y: row, label: `φ${i + 1}`, color: COLORS[i % COLORS.length] })),
      {
        xLabel: "r [m]",
        vlines: gauges.map((g, j) => ({ x: g, label: `G${j + 1}`, color: "#6e7781" })),
        hlines: [{ y: 0, color: "#9aa3ad", dash: [] }],
      },
    );
  }
}
