// Reference panel: the kind picker and the forms of its parameters, from the OpenAPI schema of
// PUT /api/reference (a union over kinds). The parameters every kind shares (offset, start,
// input shaper) go under "More options". GET/PUT /api/reference answer the spec as a dict.

import { $, el, human, setStatus, toast } from "./dom.js";
import { plainText, resolveRef, SchemaForm, schemaFields } from "./forms.js";

// Values offered for required reference parameters that have no default (the paper's cases).
const SUGGESTED = { amplitude: 1.57, frequency_hz: 0.318, times: [0, 1, 2], values: [0, 0.5, 0.5] };
const SUGGESTED_BY_KIND = { sine: { amplitude: 0.2617 }, square: { amplitude: 0.2617 }, chirp: { amplitude: 0.2 } };

export class ReferencePanel {
  constructor(ctx) {
    this.ctx = ctx;
    this.kinds = new Map(); // kind -> {fields, description}
    this.common = new Set();
    this.form = null;
    this.more = null;
    this.dirty = false;
    $("#reference-kind").addEventListener("change", () => {
      const kind = $("#reference-kind").value;
      this.show(kind, ctx.state.reference?.kind === kind ? ctx.state.reference : null);
      this.markDirty(true);
    });
    $("#reference-apply").addEventListener("click", () => this.apply());
    ctx.bus.on("lease", ({ mine }) => this.forms().forEach((f) => f.setDisabled(!mine)));
  }

  forms() {
    return [this.form, this.more].filter(Boolean);
  }

  /** Kinds and their fields from the OpenAPI document (fetched once by main). */
  setSchema(openapi) {
    const op = openapi.paths["/api/reference"].put;
    const union = resolveRef(op.requestBody.content["application/json"].schema, openapi);
    for (const v of union.oneOf || union.anyOf || []) {
      const variant = resolveRef(v, openapi);
      const kindProp = resolveRef(variant.properties.kind, openapi);
      const kind = kindProp.const ?? kindProp.enum?.[0] ?? kindProp.default;
      if (kind) this.kinds.set(kind, { fields: schemaFields(variant, openapi), description: plainText(variant.description) });
    }
    const all = [...this.kinds.values()];
    this.common = new Set(
      all.length > 1 ? all[0].fields.map((f) => f.name).filter((n) => n !== "kind" && all.every((k) => k.fields.some((f) => f.name === n))) : [],
    );
    $("#reference-kind").replaceChildren(...[...this.kinds.keys()].map((k) => el("option", { value: k, textContent: human(k) })));
  }

  async load() {
    const r = await this.ctx.api.get("/api/reference", { auth: false });
    this.ctx.state.reference = r;
    if (!this.dirty) this.show(r.kind, r);
  }

  show(kind, values) {
    const info = this.kinds.get(kind);
    if (!info) return;
    $("#reference-kind").value = kind;
    $("#reference-desc").textContent = info.description;
    const suggested = { ...SUGGESTED, ...(SUGGESTED_BY_KIND[kind] || {}) };
    const fields = info.fields.map((f) => ({
      ...f,
      default: f.default !== undefined ? f.default : suggested[f.name],
      description: f.description.replace(/^\[[^\]]+\]\s*,?\s*/, "").replace(/\s*\[[^\]]+\]/, "").trim(),
    }));
    const onChange = () => this.markDirty(true);
    this.form = new SchemaForm($("#reference-form"), fields.filter((f) => !this.common.has(f.name)), { onChange, idPrefix: "ref" });
    this.more = new SchemaForm($("#reference-form-more"), fields.filter((f) => this.common.has(f.name)), { onChange, idPrefix: "refmore" });
    for (const f of this.forms()) {
      f.setDisabled(!this.ctx.state.lease.mine);
      if (values) f.setValues(values);
    }
  }

  markDirty(dirty) {
    this.dirty = dirty;
    setStatus("#reference-status", dirty ? "edited — applied on Run or Apply" : "", "pending");
  }

  /** PUT the reference in the forms; true when the server took it. */
  async apply() {
    const { api, state, explain } = this.ctx;
    if (!this.form) return false;
    let body;
    try {
      body = Object.assign({}, ...this.forms().map((f) => f.values()));
    } catch (err) {
      toast(String(err.message));
      return false;
    }
    body.kind = $("#reference-kind").value;
    try {
      state.reference = await api.put("/api/reference", body);
      this.dirty = false;
      for (const f of this.forms()) f.clearErrors();
      setStatus("#reference-status", `${human(body.kind)} reference applied`);
      return true;
    } catch (err) {
      const message = explain(err);
      const field = err.field ? String(err.field).split(".").pop() : null;
      if (!field || !this.forms().some((f) => f.setError(field, message))) toast(message);
      if (field && this.more && this.more.inputs.has(field)) $("#reference-more").open = true;
      setStatus("#reference-status", `not applied: ${message}`, "error");
      return false;
    }
  }
}
