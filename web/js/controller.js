// Controller panel: the control-law picker and the gain form generated from its JSON schema.
//
// GET /api/controllers answers [{name, description, gains_schema, defaults}];
// GET/PUT /api/controller and PATCH /api/controller/gains answer {name, gains}.
// Each gain edit is sent once (SchemaForm commits a value once), and only to the controller
// whose form it was typed in: an edit left over from before a switch is dropped.
// Beside the gains: the sampled loop's stability margins on this rig (GET /api/controller's
// `margins`, from controlcore.margins), in red when the loop would not hold the rig's delay.

import { $, el, human, setStatus, toast } from "./dom.js";
import { plainText, SchemaForm, schemaFields } from "./forms.js";

export class ControllerPanel {
  constructor(ctx) {
    this.ctx = ctx;
    this.controllers = [];
    this.form = null;
    this.pending = Promise.resolve(); // the last controller switch, gain sends wait for it
    $("#controller-select").addEventListener("change", () => this.pick($("#controller-select").value));
    ctx.bus.on("lease", ({ mine }) => this.form && this.form.setDisabled(!mine));
    ctx.bus.on("state", (s) => this.follow(s.controller));
  }

  async load() {
    const { api, state } = this.ctx;
    this.controllers = (await api.get("/api/controllers", { auth: false })).map((c) => ({
      ...c,
      description: plainText(c.description || c.gains_schema.description),
    }));
    $("#controller-select").replaceChildren(
      ...this.controllers.map((c) => el("option", { value: c.name, textContent: human(c.name) })),
    );
    const current = await api.get("/api/controller", { auth: false });
    this.form = null;
    this.show(current);
    state.controller = current;
    this.showMargins(current.margins, current.margins_matched);
  }

  /** Ask the server for the live controller's margins again (after any change). */
  async refreshMargins() {
    const seq = (this.marginSeq = (this.marginSeq || 0) + 1);
    try {
      const current = await this.ctx.api.get("/api/controller", { auth: false });
      if (seq === this.marginSeq) this.showMargins(current.margins, current.margins_matched);
    } catch {
      /* the margins inform; a failed read leaves the last ones shown */
    }
  }

  /** `m`: the live pair (designed on the design model, run on the rig); `matched` (only when
   * the design model differs from the rig's truth): the same law designed on the truth. */
  showMargins(m, matched) {
    const box = $("#controller-margins");
    if (!m || m.error || m.stable === undefined) {
      box.textContent = m && m.error ? `margins: ${m.error}` : "";
      box.classList.remove("margin-bad");
      return;
    }
    const ms = (s) => (s === null || s === undefined ? "∞" : `${(1000 * s).toFixed(2)} ms`);
    const holds = m.stable && (m.delay_margin_s === null || m.delay_margin_s >= m.delay_s);
    const summary = (x) => {
      const mode = x.first_flexible_mode;
      return (
        (x.stable ? "stable" : `unstable (|λ| ${x.spectral_radius.toFixed(5)})`) +
        ` · tolerates up to ${ms(x.delay_margin_s)}` +
        (x.gain_margin ? ` · gain margin ${x.gain_margin.toFixed(2)}` : "") +
        (mode ? ` · first flexible mode ${mode.frequency_hz.toFixed(2)} Hz, ζ ${mode.zeta.toFixed(3)}` : "")
      );
    };
    const known = matched && matched.stable !== undefined;
    box.textContent =
      `Sampled loop on this rig (${ms(m.delay_s)} delay)` +
      (known ? ", designed on the design model" : "") +
      `: ${summary(m)}` +
      (known ? ` — designed on the rig's true parameters: ${summary(matched)}` : "");
    box.classList.toggle("margin-bad", !holds);
    box.dataset.holds = String(holds);
  }

  /** A controller another tab (or a script) set: shown when it differs from ours. */
  follow(ctrl) {
    const cur = this.ctx.state.controller;
    if (!ctrl || !ctrl.name) return;
    if (cur && ctrl.name === cur.name && JSON.stringify(ctrl.gains) === JSON.stringify(cur.gains)) return;
    this.ctx.state.controller = ctrl;
    this.show(ctrl);
    this.refreshMargins();
  }

  show({ name, gains }) {
    const c = this.controllers.find((x) => x.name === name);
    if (!c) return;
    $("#controller-select").value = name;
    $("#controller-desc").textContent = c.description;
    if (!this.form || this.form.controllerName !== name) {
      // The unit is shown beside the label, so the description drops its "[unit]".
      const fields = schemaFields(c.gains_schema).map((f) => ({
        ...f,
        description: f.description.replace(/\s*\[[^\]]+\]\s*/, " ").trim(),
      }));
      const form = new SchemaForm($("#gain-form"), fields, {
        onChange: (field, value) => this.sendGain(form, field, value),
        idPrefix: "gain",
      });
      form.controllerName = name;
      form.setDisabled(!this.ctx.state.lease.mine);
      this.form = form;
    }
    this.form.setValues(gains || c.defaults);
  }

  async sendGain(form, name, value) {
    const { api, state, explain } = this.ctx;
    await this.pending;
    if (form !== this.form || state.controller?.name !== form.controllerName) return;
    setStatus("#gain-status", "applying…", "pending");
    try {
      const res = await api.patch("/api/controller/gains", { gains: { [name]: value } });
      state.controller = res;
      setStatus("#gain-status", `${name} = ${value} applied${state.mode === "RUNNING" ? " live" : ""}`);
      form.setError(name, "");
      this.refreshMargins();
    } catch (err) {
      form.uncommit(name);
      const message = explain(err);
      const field = err.field ? String(err.field).split(".").pop() : name;
      if (!form.setError(field, message)) form.setError(name, message);
      setStatus("#gain-status", `not applied: ${message}`, "error");
    }
  }

  pick(name) {
    const { api, state, explain } = this.ctx;
    const c = this.controllers.find((x) => x.name === name);
    this.pending = (async () => {
      try {
        const res = await api.put("/api/controller", { name, gains: c.defaults });
        state.controller = res;
        this.form = null;
        this.show(res);
        setStatus("#gain-status", `${human(name)} selected`);
        this.refreshMargins();
      } catch (err) {
        toast(explain(err));
        if (state.controller) this.show(state.controller);
      }
    })();
    return this.pending;
  }
}
