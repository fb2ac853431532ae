// Canvas charts: live strip charts over a shared sample ring, and static x–y plots.
//
// Strip charts draw every sample honestly: when there are more samples than pixel columns each
// column is drawn as the vertical span [min, max] of its samples, so a 45 Hz oscillation in a
// 10 s window shows as its envelope instead of aliasing away.

const DPR_MAX = 2;

/** Ticks at 1, 2, 2.5, 5 × 10^k covering [lo, hi], about `count` of them and at least two
 * (one tick alone gives no scale). */
export function niceTicks(lo, hi, count = 5) {
  if (!(hi > lo)) return [lo];
  const raw = (hi - lo) / Math.max(1, count);
  const mag = 10 ** Math.floor(Math.log10(raw));
  const steps = [0.5, 1, 2, 2.5, 5, 10].map((m) => m * mag);
  let k = steps.findIndex((s) => s >= raw);
  if (k < 0) k = steps.length - 1;
  for (; ; k--) {
    const step = steps[k];
    const out = [];
    for (let v = Math.ceil(lo / step) * step; v <= hi + step * 1e-9; v += step) {
      out.push(Math.abs(v) < step * 1e-9 ? 0 : v);
    }
    if (out.length >= 2 || k === 0) return out;
  }
}

export function formatTick(v, span) {
  const digits = span >= 50 ? 0 : span >= 5 ? 1 : span >= 0.5 ? 2 : span >= 0.05 ? 3 : 4;
  return v.toFixed(Math.max(0, Math.min(6, digits)));
}

/** Fixed-capacity column store of stream samples (one Float64Array per field). */
export class SampleRing {
  constructor(capacity = 16384) {
    this.capacity = capacity;
    this.fields = [];
    this.cols = new Map();
    this.start = 0;
    this.length = 0;
    this.version = 0;
  }

  setFields(fields) {
    if (this.fields.length === fields.length && this.fields.every((f, i) => f === fields[i])) return;
    this.fields = [...fields];
    this.cols = new Map(fields.map((f) => [f, new Float64Array(this.capacity)]));
    this.clear();
  }

  clear() {
    this.start = 0;
    this.length = 0;
    this.version += 1;
  }

  /** Append rows (arrays ordered as `fields`). */
  push(rows) {
    if (!rows.length) return;
    const cols = this.fields.map((f) => this.cols.get(f));
    const tIdx = this.fields.indexOf("t");
    for (const row of rows) {
      if (tIdx >= 0 && this.length > 0 && row[tIdx] < this.last("t")) this.clear();
      const slot = (this.start + this.length) % this.capacity;
      for (let j = 0; j < cols.length; j++) cols[j][slot] = row[j];
      if (this.length < this.capacity) this.length += 1;
      else this.start = (this.start + 1) % this.capacity;
    }
    this.version += 1;
  }

  get(field, i) {
    return this.cols.get(field)[(this.start + i) % this.capacity];
  }

  last(field) {
    if (!this.length || !this.cols.has(field)) return NaN;
    return this.get(field, this.length - 1);
  }

  first(field) {
    if (!this.length || !this.cols.has(field)) return NaN;
    return this.get(field, 0);
  }

  /** First logical index with t >= value (binary search; t is non-decreasing). */
  lowerBound(value) {
    let lo = 0;
    let hi = this.length;
    const col = this.cols.get("t");
    while (lo < hi) {
      const mid = (lo + hi) >> 1;
      if (col[(this.start + mid) % this.capacity] < value) lo = mid + 1;
      else hi = mid;
    }
    return lo;
  }

  /** A deep copy (used to freeze the charts on pause). */
  clone() {
    const c = new SampleRing(this.capacity);
    c.fields = [...this.fields];
    c.cols = new Map([...this.cols].map(([k, v]) => [k, v.slice()]));
    c.start = this.start;
    c.length = this.length;
    return c;
  }
}

const LINE_H = 20; // [px] one line of title or legend above the plot

/** Do two boxes {x, y, w, h} overlap? */
export function overlaps(a, b) {
  return a.x < b.x + b.w && b.x < a.x + a.w && a.y < b.y + b.h && b.y < a.y + a.h;
}

/**
 * Base: a canvas sized to its CSS box, with plot margins and axis drawing.
 *
 * Above the plot: the title and its unit at the left, the legend at the right, on one line
 * when they fit, else the legend on a second line (the title is never cut for the legend).
 * Every text drawn is noted in `boxes` ({what, text, x, y, w, h} in CSS px), and a tick label
 * that would overlap another text or leave the canvas is left out: the layout can be checked.
 */
class CanvasPlot {
  constructor(canvas, opts = {}) {
    this.canvas = canvas;
    this.ctx = canvas.getContext("2d");
    this.margin = { left: 64, right: 12, top: 30, bottom: 26, ...(opts.margin || {}) };
    this.baseTop = this.margin.top;
    this.title = opts.title || "";
    this.legendRoom = 0; // [px] the legend's width along the title line
    this.legendRows = 1; // 1: beside the title; 2: on a line of its own below it
    this.unit = opts.unit || "";
    this.font = opts.font || "15px system-ui, 'DejaVu Sans', sans-serif";
    this.smallFont = opts.smallFont || "13px system-ui, 'DejaVu Sans', sans-serif";
    this.width = 0;
    this.height = 0;
    this.boxes = [];
  }

  resize() {
    const rect = this.canvas.getBoundingClientRect();
    const dpr = Math.min(window.devicePixelRatio || 1, DPR_MAX);
    const w = Math.max(50, Math.round(rect.width));
    const h = Math.max(50, Math.round(rect.height));
    if (w !== this.width || h !== this.height || this.canvas.width !== Math.round(w * dpr)) {
      this.width = w;
      this.height = h;
      this.canvas.width = Math.round(w * dpr);
      this.canvas.height = Math.round(h * dpr);
    }
    this.ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  }

  get plotRect() {
    const m = this.margin;
    return { x: m.left, y: m.top, w: this.width - m.left - m.right, h: this.height - m.top - m.bottom };
  }

  /** Width [px] of the title and its unit. */
  titleWidth() {
    const ctx = this.ctx;
    ctx.font = `600 ${this.font}`;
    let w = ctx.measureText(this.title).width;
    if (this.unit) {
      ctx.font = this.smallFont;
      w += ctx.measureText(`[${this.unit}]`).width + 8;
    }
    return w;
  }

  /** Decide the title lines for a legend `legendW` px wide (call after resize, before drawing). */
  layoutTop(legendW) {
    this.legendRoom = legendW;
    const plotW = this.width - this.margin.left - this.margin.right;
    const oneLine = !legendW || this.titleWidth() + 16 + legendW <= plotW;
    this.legendRows = oneLine ? 1 : 2;
    this.margin.top = this.baseTop + (oneLine ? 0 : LINE_H);
  }

  /** Note a text box; false (and not noted) if it overlaps one noted or leaves the canvas. */
  place(box, { force = false } = {}) {
    const inside = box.x >= 0 && box.y >= 0 && box.x + box.w <= this.width && box.y + box.h <= this.height;
    if (!force && (!inside || this.boxes.some((b) => overlaps(b, box)))) return false;
    this.boxes.push(box);
    return true;
  }

  textBox(what, text, x, y, align, baseline, font) {
    const ctx = this.ctx;
    ctx.font = font;
    const w = ctx.measureText(text).width;
    const h = parseFloat(font.match(/(\d+(?:\.\d+)?)px/)[1]);
    const left = align === "right" ? x - w : align === "center" ? x - w / 2 : x;
    const top = baseline === "top" ? y : baseline === "middle" ? y - h / 2 : y - 0.8 * h;
    return { what, text, x: left, y: top, w, h };
  }

  drawFrame(x0, x1, y0, y1, { xLabel = "", hlines = [], vlines = [] } = {}) {
    const ctx = this.ctx;
    const r = this.plotRect;
    this.boxes = [];
    ctx.clearRect(0, 0, this.width, this.height);
    ctx.fillStyle = "#ffffff";
    ctx.fillRect(r.x, r.y, r.w, r.h);
    ctx.lineWidth = 1;
    // The title, its unit and the x label first: tick labels make way for them.
    ctx.fillStyle = "#1f2328";
    ctx.textAlign = "left";
    ctx.textBaseline = "alphabetic";
    const titleY = r.y - 9 - (this.legendRows - 1) * LINE_H;
    const title = this.fittedTitle(this.legendRows === 1 ? r.w - this.legendRoom : r.w);
    const tb = this.textBox("title", title, r.x, titleY, "left", "alphabetic", `600 ${this.font}`);
    this.place(tb, { force: true });
    ctx.fillText(title, r.x, titleY);
    if (this.unit) {
      const ub = this.textBox("unit", `[${this.unit}]`, r.x + tb.w + 8, titleY, "left", "alphabetic", this.smallFont);
      this.place(ub, { force: true });
      ctx.fillStyle = "#57606a";
      ctx.fillText(`[${this.unit}]`, ub.x, titleY);
    }
    ctx.font = this.smallFont;
    if (xLabel) {
      ctx.fillStyle = "#57606a";
      ctx.textBaseline = "top";
      // Room below the tick labels: centred there; else left of the first x tick.
      const below = this.margin.bottom >= 38;
      const [lx, ly, align] = below ? [r.x + r.w / 2, r.y + r.h + 22, "center"] : [r.x - 6, r.y + r.h + 4, "right"];
      ctx.textAlign = align;
      this.place(this.textBox("xlabel", xLabel, lx, ly, align, "top", this.smallFont), { force: true });
      ctx.fillText(xLabel, lx, ly);
    }
    // Grid and y ticks.
    ctx.font = this.smallFont;
    ctx.textAlign = "right";
    ctx.textBaseline = "middle";
    for (const v of niceTicks(y0, y1, Math.max(2, Math.floor(r.h / 40)))) {
      const y = this.yPix(v, y0, y1);
      ctx.strokeStyle = v === 0 ? "#9aa3ad" : "#e3e7eb";
      ctx.beginPath();
      ctx.moveTo(r.x, y);
      ctx.lineTo(r.x + r.w, y);
      ctx.stroke();
      const text = formatTick(v, y1 - y0);
      if (!this.place(this.textBox("ytick", text, r.x - 6, y, "right", "middle", this.smallFont))) continue;
      ctx.fillStyle = "#30363d";
      ctx.fillText(text, r.x - 6, y);
    }
    ctx.textAlign = "center";
    ctx.textBaseline = "top";
    for (const v of niceTicks(x0, x1, Math.max(2, Math.floor(r.w / 90)))) {
      const x = this.xPix(v, x0, x1);
      ctx.strokeStyle = "#eef1f4";
      ctx.beginPath();
      ctx.moveTo(x, r.y);
      ctx.lineTo(x, r.y + r.h);
      ctx.stroke();
      const text = formatTick(v, x1 - x0);
      if (!this.place(this.textBox("xtick", text, x, r.y + r.h + 4, "center", "top", this.smallFont))) continue;
      ctx.fillStyle = "#30363d";
      ctx.fillText(text, x, r.y + r.h + 4);
    }
    for (const line of hlines) {
      if (!(line.y >= y0 && line.y <= y1)) continue;
      const y = this.yPix(line.y, y0, y1);
      ctx.save();
      ctx.strokeStyle = line.color || "#b42318";
      ctx.setLineDash(line.dash || [6, 4]);
      ctx.lineWidth = 1.5;
      ctx.beginPath();
      ctx.moveTo(r.x, y);
      ctx.lineTo(r.x + r.w, y);
      ctx.stroke();
      if (line.label) {
        ctx.fillStyle = line.color || "#b42318";
        ctx.textAlign = "right";
        ctx.textBaseline = line.y >= 0 ? "top" : "bottom";
        ctx.fillText(line.label, r.x + r.w - 4, y + (line.y >= 0 ? 2 : -2));
      }
      ctx.restore();
    }
    for (const line of vlines) {
      if (!(line.x >= x0 && line.x <= x1)) continue;
      const x = this.xPix(line.x, x0, x1);
      ctx.save();
      ctx.strokeStyle = line.color || "#6e7781";
      ctx.setLineDash(line.dash || [4, 4]);
      ctx.beginPath();
      ctx.moveTo(x, r.y);
      ctx.lineTo(x, r.y + r.h);
      ctx.stroke();
      if (line.label) {
        ctx.fillStyle = line.color || "#6e7781";
        ctx.textAlign = "left";
        ctx.textBaseline = "top";
        ctx.fillText(line.label, x + 3, r.y + 2);
      }
      ctx.restore();
    }
    ctx.strokeStyle = "#8c959f";
    ctx.strokeRect(r.x + 0.5, r.y + 0.5, r.w - 1, r.h - 1);
  }

  /** The title, shortened with "…" only if it and its unit alone do not fit in `room` px. */
  fittedTitle(room) {
    if (this.fitted?.room === room) return this.fitted.text;
    const ctx = this.ctx;
    const unitWidth = () => {
      if (!this.unit) return 0;
      ctx.font = this.smallFont;
      const w = ctx.measureText(`[${this.unit}]`).width + 8;
      ctx.font = `600 ${this.font}`;
      return w;
    };
    const avail = room - unitWidth() - 16;
    ctx.font = `600 ${this.font}`;
    let text = this.title;
    if (ctx.measureText(text).width > avail) {
      let words = this.title.split(" ");
      const tooWide = () => ctx.measureText(`${words.join(" ")}…`).width > avail;
      while (words.length > 1 && tooWide()) words = words.slice(0, -1);
      text = `${words.join(" ").replace(/[,;:]$/, "")}…`;
    }
    this.fitted = { room, text };
    return text;
  }

  /** Width [px] the legend of `entries` takes along the title line (see drawLegend). */
  legendWidth(entries) {
    const ctx = this.ctx;
    ctx.font = this.smallFont;
    let w = 0;
    for (const e of entries) {
      const text = e.value === undefined ? e.label : `${e.label} ${e.value}`;
      w += ctx.measureText(text).width + 34;
    }
    return w;
  }

  xPix(v, x0, x1) {
    const r = this.plotRect;
    return r.x + ((v - x0) / (x1 - x0)) * r.w;
  }

  yPix(v, y0, y1) {
    const r = this.plotRect;
    return r.y + r.h - ((v - y0) / (y1 - y0)) * r.h;
  }

  /** The legend, right-aligned on the title line or the line below it (see layoutTop). */
  drawLegend(entries) {
    const ctx = this.ctx;
    const r = this.plotRect;
    const y = r.y - 9;
    ctx.font = this.smallFont;
    ctx.textBaseline = "alphabetic";
    ctx.textAlign = "left";
    let x = r.x + r.w;
    for (let i = entries.length - 1; i >= 0; i--) {
      const e = entries[i];
      const text = e.value === undefined ? e.label : `${e.label} ${e.value}`;
      const w = ctx.measureText(text).width;
      x -= w;
      ctx.fillStyle = "#1f2328";
      ctx.fillText(text, x, y);
      this.place(this.textBox("legend", text, x, y, "left", "alphabetic", this.smallFont), { force: true });
      x -= 20;
      ctx.strokeStyle = e.color;
      ctx.lineWidth = 3;
      ctx.setLineDash(e.dash || []);
      ctx.beginPath();
      ctx.moveTo(x, y - 5);
      ctx.lineTo(x + 15, y - 5);
      ctx.stroke();
      ctx.setLineDash([]);
      x -= 14;
    }
  }
}

/** Y range with hysteresis: grows at once, shrinks only when the data uses < 40 % of it. */
class AutoRange {
  constructor(minSpan) {
    this.minSpan = minSpan;
    this.lo = -minSpan / 2;
    this.hi = minSpan / 2;
  }

  fit(lo, hi) {
    if (!Number.isFinite(lo) || !Number.isFinite(hi)) return [this.lo, this.hi];
    let span = Math.max(hi - lo, this.minSpan);
    const mid = (hi + lo) / 2;
    const want = [mid - span * 0.56, mid + span * 0.56];
    const cur = this.hi - this.lo;
    const inside = lo >= this.lo && hi <= this.hi;
    if (!inside || span < 0.4 * cur) {
      this.lo = want[0];
      this.hi = want[1];
    }
    return [this.lo, this.hi];
  }
}

/**
 * A live strip chart of some stream fields.
 * series: [{key, label, color, scale, width, dash}]; value shown = raw × scale.
 */
export class StripChart extends CanvasPlot {
  constructor(canvas, opts) {
    super(canvas, opts);
    this.series = opts.series;
    this.range = new AutoRange(opts.minSpan ?? 1);
    this.fixedRange = opts.fixedRange || null; // () => [lo, hi] | null
    this.hlines = opts.hlines || (() => []);
    this.digits = opts.digits ?? 3;
    this.hoverT = null;
    this.selection = null;
    this.lastExtent = null;
  }

  draw(ring, t0, t1) {
    this.resize();
    // Room for the legend at its widest value (a stable width: the layout does not flicker).
    const widest = `-88.${"8".repeat(this.digits)}`;
    this.layoutTop(this.legendWidth(this.series.map((s) => ({ label: s.label, value: widest }))));
    const r = this.plotRect;
    const i0 = Math.max(0, ring.lowerBound(t0) - 1);
    const i1 = Math.min(ring.length, ring.lowerBound(t1) + 1);
    // Y extent over the visible samples.
    let lo = Infinity;
    let hi = -Infinity;
    for (const s of this.series) {
      const col = ring.cols.get(s.key);
      if (!col) continue;
      const k = s.scale ?? 1;
      for (let i = i0; i < i1; i++) {
        const v = col[(ring.start + i) % ring.capacity] * k;
        if (v < lo) lo = v;
        if (v > hi) hi = v;
      }
    }
    // A fixed range (the torque chart: ± its limit) clips what lies beyond it.
    const fixed = this.fixedRange ? this.fixedRange() : null;
    const [y0, y1] = fixed || this.range.fit(lo, hi);
    this.lastExtent = { t0, t1, y0, y1 };
    this.drawFrame(t0, t1, y0, y1, { xLabel: "t [s]", hlines: this.hlines() });
    const ctx = this.ctx;
    ctx.save();
    ctx.beginPath();
    ctx.rect(r.x, r.y, r.w, r.h);
    ctx.clip();
    const tcol = ring.cols.get("t");
    for (const s of this.series) {
      const col = ring.cols.get(s.key);
      if (!col || !tcol || i1 - i0 < 1) continue;
      this.drawSeries(ring, tcol, col, s, i0, i1, t0, t1, y0, y1);
    }
    if (this.selection) {
      const [a, b] = this.selection;
      ctx.fillStyle = "rgba(9, 105, 218, 0.15)";
      const xa = this.xPix(Math.min(a, b), t0, t1);
      const xb = this.xPix(Math.max(a, b), t0, t1);
      ctx.fillRect(xa, r.y, xb - xa, r.h);
    }
    ctx.restore();
    // Legend with the latest (or hovered) values.
    let idx = ring.length - 1;
    if (this.hoverT !== null && ring.length) {
      idx = Math.min(ring.length - 1, ring.lowerBound(this.hoverT));
      const x = this.xPix(this.hoverT, t0, t1);
      ctx.strokeStyle = "#57606a";
      ctx.setLineDash([3, 3]);
      ctx.beginPath();
      ctx.moveTo(x, r.y);
      ctx.lineTo(x, r.y + r.h);
      ctx.stroke();
      ctx.setLineDash([]);
    }
    this.drawLegend(
      this.series.map((s) => ({
        label: s.label,
        color: s.color,
        dash: s.dash,
        value:
          idx >= 0 && ring.cols.has(s.key)
            ? (ring.get(s.key, idx) * (s.scale ?? 1)).toFixed(this.digits)
            : "–",
      })),
    );
  }

  drawSeries(ring, tcol, col, s, i0, i1, t0, t1, y0, y1) {
    const ctx = this.ctx;
    const r = this.plotRect;
    const k = s.scale ?? 1;
    const cap = ring.capacity;
    const st = ring.start;
    const xs = r.w / (t1 - t0);
    const ys = r.h / (y1 - y0);
    const yb = r.y + r.h;
    const width = s.width ?? 2;
    const dense = i1 - i0 > r.w * 1.5; // more samples than pixel columns
    if (dense && !s.dash) {
      this.fillEnvelope(tcol, col, k, cap, st, i0, i1, t0, xs, ys, y0, yb, width, s.color);
      return;
    }
    ctx.strokeStyle = s.color;
    ctx.setLineDash(s.dash || []);
    ctx.lineJoin = "round";
    ctx.beginPath();
    if (!dense) {
      ctx.lineWidth = width;
      for (let i = i0; i < i1; i++) {
        const j = (st + i) % cap;
        const x = r.x + (tcol[j] - t0) * xs;
        const y = yb - (col[j] * k - y0) * ys;
        if (i === i0) ctx.moveTo(x, y);
        else ctx.lineTo(x, y);
      }
    } else {
      // A dashed dense series (the reference): one point per pixel column, stroked as a
      // one-pixel line, which a software rasteriser draws an order of magnitude faster than
      // a wide one.
      ctx.lineWidth = 1;
      let colX = -1;
      for (let i = i0; i < i1; i++) {
        const j = (st + i) % cap;
        const cx = Math.floor((tcol[j] - t0) * xs);
        if (cx === colX) continue;
        colX = cx;
        const y = yb - (col[j] * k - y0) * ys;
        if (i === i0) ctx.moveTo(r.x + cx + 0.5, y);
        else ctx.lineTo(r.x + cx + 0.5, y);
      }
    }
    ctx.stroke();
    ctx.setLineDash([]);
  }

  /**
   * More samples than pixel columns: fill, column by column, the span [min, max] of the
   * column's samples widened to the line width, as one polygon (the upper edge left to right,
   * the lower edge back). It looks like the stroked line it replaces, shows a fast
   * oscillation as its envelope, and costs a fraction of a wide stroke's rasterisation (a
   * 2-px stroke of the min/max zig-zag took most of a frame in software-rendered Chromium).
   */
  fillEnvelope(tcol, col, k, cap, st, i0, i1, t0, xs, ys, y0, yb, width, color) {
    const r = this.plotRect;
    const n = Math.ceil(r.w) + 1;
    const top = this.envTop?.length === n ? this.envTop : (this.envTop = new Float64Array(n));
    const bot = this.envBot?.length === n ? this.envBot : (this.envBot = new Float64Array(n));
    top.fill(Infinity);
    bot.fill(-Infinity);
    for (let i = i0; i < i1; i++) {
      const j = (st + i) % cap;
      const cx = Math.floor((tcol[j] - t0) * xs);
      if (cx < 0 || cx >= n) continue;
      const y = yb - (col[j] * k - y0) * ys;
      if (y < top[cx]) top[cx] = y;
      if (y > bot[cx]) bot[cx] = y;
    }
    // Widen each column to meet its left neighbour, so that a steep edge stays unbroken.
    let havePrev = false;
    let pTop = 0;
    let pBot = 0;
    for (let c = 0; c < n; c++) {
      if (top[c] === Infinity) continue;
      const t = top[c];
      const b = bot[c];
      if (havePrev) {
        if (pBot < t) top[c] = pBot;
        if (pTop > b) bot[c] = pTop;
      }
      havePrev = true;
      pTop = t;
      pBot = b;
    }
    const half = width / 2;
    const ctx = this.ctx;
    ctx.fillStyle = color;
    ctx.beginPath();
    // Each column exactly one pixel wide, so that what is drawn in a column is its samples.
    let first = -1;
    let last = -1;
    for (let c = 0; c < n; c++) {
      if (top[c] === Infinity) continue;
      if (first < 0) {
        first = c;
        ctx.moveTo(r.x + c, top[c] - half);
      } else ctx.lineTo(r.x + c, top[c] - half);
      ctx.lineTo(r.x + c + 1, top[c] - half);
      last = c;
    }
    if (first < 0) return;
    for (let c = last; c >= first; c--) {
      if (top[c] === Infinity) continue;
      ctx.lineTo(r.x + c + 1, bot[c] + half);
      ctx.lineTo(r.x + c, bot[c] + half);
    }
    ctx.closePath();
    ctx.fill();
  }

  /** Time at a client x coordinate, or null outside the plot. */
  timeAt(clientX) {
    if (!this.lastExtent) return null;
    const rect = this.canvas.getBoundingClientRect();
    const r = this.plotRect;
    const x = clientX - rect.left - r.x;
    if (x < 0 || x > r.w) return null;
    const { t0, t1 } = this.lastExtent;
    return t0 + (x / r.w) * (t1 - t0);
  }
}

/**
 * A static x–y plot: series [{x, y, label, color, dash, width, legend}] of equal-length arrays
 * (`legend: false` leaves a series out of the legend).
 */
export class LinePlot extends CanvasPlot {
  constructor(canvas, opts = {}) {
    super(canvas, { ...opts, margin: { bottom: 42, ...(opts.margin || {}) } });
    this.series = [];
    this.xLabel = opts.xLabel || "";
    this.vlines = [];
    this.hlines = [];
    this.yMinSpan = opts.minSpan ?? 0;
    this.message = opts.message || "";
  }

  setData(series, { vlines = [], hlines = [], xLabel } = {}) {
    this.series = series;
    this.vlines = vlines;
    this.hlines = hlines;
    if (xLabel !== undefined) this.xLabel = xLabel;
    this.message = "";
    this.draw();
  }

  draw() {
    this.resize();
    let x0 = Infinity;
    let x1 = -Infinity;
    let y0 = Infinity;
    let y1 = -Infinity;
    for (const s of this.series) {
      for (let i = 0; i < s.x.length; i++) {
        const x = s.x[i];
        const y = s.y[i];
        if (!Number.isFinite(x) || !Number.isFinite(y)) continue;
        if (x < x0) x0 = x;
        if (x > x1) x1 = x;
        if (y < y0) y0 = y;
        if (y > y1) y1 = y;
      }
    }
    if (!(x1 > x0)) {
      x0 = 0;
      x1 = 1;
    }
    if (!(y1 >= y0)) {
      y0 = -1;
      y1 = 1;
    }
    const span = Math.max(y1 - y0, this.yMinSpan, 1e-12);
    const mid = (y0 + y1) / 2;
    y0 = mid - span * 0.55;
    y1 = mid + span * 0.55;
    const legend = this.series.filter((s) => s.legend !== false).map((s) => ({ label: s.label, color: s.color, dash: s.dash }));
    this.layoutTop(this.legendWidth(legend));
    this.drawFrame(x0, x1, y0, y1, { xLabel: this.xLabel, vlines: this.vlines, hlines: this.hlines });
    const ctx = this.ctx;
    const r = this.plotRect;
    ctx.save();
    ctx.beginPath();
    ctx.rect(r.x, r.y, r.w, r.h);
    ctx.clip();
    for (const s of this.series) {
      ctx.strokeStyle = s.color;
      ctx.lineWidth = s.width ?? 2;
      ctx.setLineDash(s.dash || []);
      ctx.beginPath();
      let started = false;
      // Decimate to about two points per pixel with min/max, like the strip charts.
      const n = s.x.length;
      const stride = Math.max(1, Math.floor(n / (r.w * 2)));
      for (let i = 0; i < n; i += stride) {
        let mn = s.y[i];
        let mx = s.y[i];
        for (let j = i + 1; j < Math.min(n, i + stride); j++) {
          if (s.y[j] < mn) mn = s.y[j];
          if (s.y[j] > mx) mx = s.y[j];
        }
        const x = this.xPix(s.x[i], x0, x1);
        if (!Number.isFinite(mn)) continue;
        if (!started) {
          ctx.moveTo(x, this.yPix(mn, y0, y1));
          started = true;
        } else ctx.lineTo(x, this.yPix(mn, y0, y1));
        if (mx !== mn) ctx.lineTo(x, this.yPix(mx, y0, y1));
      }
      ctx.stroke();
    }
    ctx.restore();
    ctx.setLineDash([]);
    if (this.message) {
      ctx.font = this.font;
      ctx.fillStyle = "#57606a";
      ctx.textAlign = "center";
      ctx.fillText(this.message, r.x + r.w / 2, r.y + r.h / 2);
    }
    this.drawLegend(legend);
  }
}
