// Forms generated from JSON schemas (the server's pydantic models): one labelled input per
// property with its units, bounds, default and help text, validated before anything is sent.

/** Follow a local "$ref" ("#/$defs/X" or "#/components/schemas/X") against `root`. */
export function resolveRef(schema, root) {
  let s = schema;
  for (let guard = 0; s && s.$ref && guard < 10; guard++) {
    const path = s.$ref.replace(/^#\//, "").split("/");
    let node = root;
    for (const p of path) node = node ? node[decodeURIComponent(p)] : undefined;
    s = node ? { ...node, ...Object.fromEntries(Object.entries(s).filter(([k]) => k !== "$ref")) } : null;
  }
  return s;
}

/** Docstring text as people read it: no reStructuredText ``literals``, one line. */
export function plainText(text) {
  return (text || "").replaceAll("``", "").replace(/\s+/g, " ").trim();
}

function unitsOf(prop) {
  for (const key of ["units", "unit", "x-units", "x-unit"]) {
    if (typeof prop[key] === "string") return prop[key];
  }
  const m = /\[([^\]]+)\]/.exec(prop.description || "");
  return m ? m[1] : "";
}

/** Flatten a property schema (anyOf with null → optional) into a field description. */
function fieldOf(name, raw, root, required) {
  let prop = resolveRef(raw, root) || {};
  // Optional means "may be null" (an empty field sends null); a field that merely has a
  // default still needs a value once its input is cleared.
  let optional = false;
  const variants = prop.anyOf || prop.oneOf;
  if (variants) {
    const nonNull = variants.map((v) => resolveRef(v, root)).filter((v) => v && v.type !== "null");
    if (nonNull.length < variants.length) optional = true;
    if (nonNull.length === 1) prop = { ...nonNull[0], ...prop, anyOf: undefined, oneOf: undefined };
  }
  let type = prop.type || (prop.enum ? "enum" : "number");
  if (prop.const !== undefined) type = "const";
  if (Array.isArray(prop.enum) && prop.enum.length) type = prop.enum.length === 1 ? "const" : "enum";
  if (type === "array") type = "numbers";
  return {
    name,
    title: prop.title || name,
    type,
    min: prop.minimum ?? prop.exclusiveMinimum,
    max: prop.maximum ?? prop.exclusiveMaximum,
    exclusiveMin: prop.exclusiveMinimum !== undefined,
    exclusiveMax: prop.exclusiveMaximum !== undefined,
    minItems: prop.minItems,
    maxItems: prop.maxItems,
    default: prop.default !== undefined ? prop.default : prop.const ?? (prop.enum ? prop.enum[0] : undefined),
    description: plainText(prop.description),
    units: unitsOf(prop),
    options: prop.enum || [],
    optional,
    required,
    examples: prop.examples,
  };
}

/** Fields of an object schema, in declaration order. */
export function schemaFields(schema, root = schema) {
  const s = resolveRef(schema, root) || {};
  const required = new Set(s.required || []);
  return Object.entries(s.properties || {}).map(([name, p]) => fieldOf(name, p, root, required.has(name)));
}

/** A bound or default as people write it: 6.283, 1e+04, −1. */
export function fmtNum(v) {
  if (typeof v !== "number") return String(v);
  if (v === 0) return "0";
  const a = Math.abs(v);
  const text = a >= 1e5 || a < 1e-3 ? v.toExponential(2).replace(/\.?0+e/, "e") : String(parseFloat(v.toPrecision(4)));
  return text.replace("-", "−");
}

function boundsText(f) {
  if (f.type !== "number" && f.type !== "integer") return "";
  const lo = f.min !== undefined ? `${f.exclusiveMin ? ">" : "≥"} ${fmtNum(f.min)}` : "";
  const hi = f.max !== undefined ? `${f.exclusiveMax ? "<" : "≤"} ${fmtNum(f.max)}` : "";
  return [lo, hi].filter(Boolean).join(", ");
}

let formCounter = 0;

export class SchemaForm {
  /**
   * container: element to fill; fields: from schemaFields; onChange(name, value, values) once
   * per edit: when a valid value that differs from the last one committed (or set) is
   * committed by Enter or by leaving the field (Enter then blur is one edit, not two).
   */
  constructor(container, fields, { onChange, idPrefix = "f" } = {}) {
    this.container = container;
    this.fields = fields;
    this.onChange = onChange || (() => {});
    this.inputs = new Map();
    this.prefix = `${idPrefix}${++formCounter}`;
    this.disabled = false;
    this.committed = new Map(); // name -> the value last sent or set, as JSON
    this.render();
  }

  render() {
    this.container.replaceChildren();
    for (const f of this.fields) {
      if (f.type === "const") continue;
      const row = document.createElement("div");
      row.className = "field";
      row.dataset.field = f.name;
      const id = `${this.prefix}-${f.name}`;
      const label = document.createElement("label");
      label.htmlFor = id;
      label.className = "field-label";
      label.textContent = f.title;
      if (f.units) {
        const u = document.createElement("span");
        u.className = "units";
        u.textContent = ` [${f.units}]`;
        label.append(u);
      }
      let input;
      if (f.type === "boolean") {
        input = document.createElement("input");
        input.type = "checkbox";
        input.checked = Boolean(f.default);
      } else if (f.type === "enum") {
        input = document.createElement("select");
        for (const o of f.options) {
          const opt = document.createElement("option");
          opt.value = String(o);
          opt.textContent = String(o);
          input.append(opt);
        }
        if (f.default !== undefined) input.value = String(f.default);
      } else if (f.type === "numbers") {
        input = document.createElement("textarea");
        input.rows = 2;
        input.placeholder = "comma-separated numbers";
        input.value = Array.isArray(f.default) ? f.default.join(", ") : "";
      } else if (f.type === "string") {
        input = document.createElement("input");
        input.type = "text";
        input.value = f.default ?? "";
      } else {
        input = document.createElement("input");
        input.type = "number";
        input.step = f.type === "integer" ? "1" : "any";
        if (f.min !== undefined && !f.exclusiveMin) input.min = String(f.min);
        if (f.max !== undefined && !f.exclusiveMax) input.max = String(f.max);
        input.value = f.default ?? "";
        if (f.optional) input.placeholder = "none";
      }
      input.id = id;
      input.name = f.name;
      input.dataset.field = f.name;
      const help = document.createElement("div");
      help.className = "help";
      const bounds = boundsText(f);
      const parts = [];
      if (f.description) parts.push(f.description);
      if (bounds) parts.push(bounds);
      if (f.default !== undefined && f.default !== null && f.type !== "numbers") parts.push(`default ${fmtNum(f.default)}`);
      help.textContent = parts.join(" · ");
      const err = document.createElement("div");
      err.className = "field-error";
      err.setAttribute("role", "alert");
      input.addEventListener("change", () => this._commit(f.name));
      input.addEventListener("keydown", (e) => {
        if (e.key === "Enter") {
          e.preventDefault();
          this._commit(f.name);
        }
      });
      input.addEventListener("input", () => this._check(f.name));
      if (f.type === "boolean") {
        const wrap = document.createElement("div");
        wrap.className = "checkbox-row";
        wrap.append(input, label);
        row.append(wrap, help, err);
      } else {
        row.append(label, input, help, err);
      }
      this.container.append(row);
      this.inputs.set(f.name, { input, err, field: f, row });
    }
    this.setDisabled(this.disabled);
  }

  /** Parse one input; returns {ok, value, message}. */
  parse(name) {
    const { input, field: f } = this.inputs.get(name);
    if (f.type === "boolean") return { ok: true, value: input.checked };
    if (f.type === "enum" || f.type === "string") return { ok: true, value: input.value };
    if (f.type === "numbers") {
      const parts = input.value.split(/[\s,;]+/).filter(Boolean);
      const values = parts.map(Number);
      if (values.some((v) => !Number.isFinite(v))) return { ok: false, message: "numbers only" };
      if (f.minItems !== undefined && values.length < f.minItems) return { ok: false, message: `at least ${f.minItems} values` };
      if (f.maxItems !== undefined && values.length > f.maxItems) return { ok: false, message: `at most ${f.maxItems} values` };
      return { ok: true, value: values };
    }
    // A number input holding something that is no number ("abc", "1e") reads as "".
    if (input.validity && input.validity.badInput) return { ok: false, message: "not a number" };
    const text = input.value.trim();
    if (text === "") {
      if (f.optional) return { ok: true, value: null };
      const dflt = f.default !== undefined && f.default !== null ? ` (default ${fmtNum(f.default)})` : "";
      return { ok: false, message: `enter a number${dflt}` };
    }
    const v = Number(text);
    if (!Number.isFinite(v)) return { ok: false, message: "not a number" };
    if (f.type === "integer" && !Number.isInteger(v)) return { ok: false, message: "whole number" };
    if (f.min !== undefined && (f.exclusiveMin ? v <= f.min : v < f.min)) return { ok: false, message: `must be ${f.exclusiveMin ? ">" : "≥"} ${fmtNum(f.min)}` };
    if (f.max !== undefined && (f.exclusiveMax ? v >= f.max : v > f.max)) return { ok: false, message: `must be ${f.exclusiveMax ? "<" : "≤"} ${fmtNum(f.max)}` };
    return { ok: true, value: v };
  }

  _check(name) {
    const r = this.parse(name);
    this.setError(name, r.ok ? "" : r.message);
    return r;
  }

  _commit(name) {
    if (this.disabled) return;
    const r = this._check(name);
    if (!r.ok) return;
    const key = JSON.stringify(r.value);
    if (this.committed.get(name) === key) return;
    this.committed.set(name, key);
    this.onChange(name, r.value);
  }

  /** Forget the committed value of `name` (a send failed: the same value may be retried). */
  uncommit(name) {
    this.committed.delete(name);
  }

  setError(name, message) {
    const entry = this.inputs.get(name);
    if (!entry) return false;
    entry.err.textContent = message || "";
    entry.row.classList.toggle("invalid", Boolean(message));
    return true;
  }

  clearErrors() {
    for (const name of this.inputs.keys()) this.setError(name, "");
  }

  /** All values; constants included. Throws if one is invalid. */
  values() {
    const out = {};
    for (const f of this.fields) {
      if (f.type === "const") {
        out[f.name] = f.default;
        continue;
      }
      const r = this.parse(f.name);
      if (!r.ok) throw new Error(`${f.title}: ${r.message}`);
      if (r.value === null && f.optional) continue;
      out[f.name] = r.value;
    }
    return out;
  }

  valid() {
    return [...this.inputs.keys()].every((n) => this._check(n).ok);
  }

  setValues(values) {
    for (const [name, v] of Object.entries(values || {})) {
      const entry = this.inputs.get(name);
      if (!entry || document.activeElement === entry.input) continue;
      const { input, field: f } = entry;
      if (f.type === "boolean") input.checked = Boolean(v);
      else if (f.type === "numbers") input.value = Array.isArray(v) ? v.join(", ") : "";
      else input.value = v === null || v === undefined ? "" : String(v);
      this.committed.set(name, JSON.stringify(v ?? null));
      this.setError(name, "");
    }
  }

  setDisabled(disabled) {
    this.disabled = disabled;
    for (const { input } of this.inputs.values()) input.disabled = disabled;
  }
}
