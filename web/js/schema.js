// The sample schema: every column of a streamed/recorded row with its unit, kind and
// description (GET /api/schema = controlcore.signals.SampleSchema.to_json():
// {columns: [{name, unit, kind, description}], width, n_gauges, n_modal, modes, strains,
// mode_names}).
// Charts, readouts and the run plot take their columns from here, not from a list in JS.

// How a unit is shown: strains as µε, lengths as mm (the sizes on this rig).
const DISPLAY = {
  1: { unit: "µε", scale: 1e6 },
  m: { unit: "mm", scale: 1e3 },
  "N m": { unit: "N·m", scale: 1 },
};

export class SampleSchema {
  constructor(json) {
    this.columns = json.columns;
    this.byName = new Map(json.columns.map((c) => [c.name, c]));
    this.strains = json.strains;
    this.modes = json.modes;
    this.modeNames = json.mode_names; // index = the `mode` column's code
  }

  has(name) {
    return this.byName.has(name);
  }

  column(name) {
    return this.byName.get(name);
  }

  /** The mode's name for a `mode` column code. */
  modeName(code) {
    return this.modeNames[code] ?? "?";
  }

  /** {unit, scale} to show column `name` in: value shown = value × scale. */
  display(name) {
    const c = this.byName.get(name);
    if (!c) return { unit: "", scale: 1 };
    // Only strains are dimensionless ratios worth µε; a dimensionless code stays as it is.
    if (c.unit === "1" && !this.strains.includes(name)) return { unit: "", scale: 1 };
    return DISPLAY[c.unit] || { unit: c.unit, scale: 1 };
  }

  /** A short label: the column name as words ("hub_angle" → "hub angle"). */
  label(name) {
    return name.replaceAll("_", " ");
  }
}

export async function loadSchema(api) {
  return new SampleSchema(await api.get("/api/schema", { auth: false }));
}
