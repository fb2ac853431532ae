"""Figures drawn with matplotlib's Agg backend (no display, no pyplot state: safe in threads).

Recorded runs (``GET /api/runs/{id}/plot.png``, ``/api/runs/compare.png``, ``flexlab plot``):
``run_figure`` draws one run against its reference, ``compare_figure`` overlays 2–6 runs on
shared axes, time-aligned at the run start or at the reference step. Long runs are drawn from
their min/max envelope at a few samples per output pixel (``server.envelopes``), which looks
the same as every sample and keeps a 600 s run fast.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import numpy as np
import numpy.typing as npt
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from .envelopes import envelope
from .run_data import RunData, controller_text, open_run

__all__ = ["run_figure", "compare_figure", "figure_png", "write_plot", "Align"]

FloatArray = npt.NDArray[np.float64]
Align = Literal["start", "step"]

# --- recorded runs (H7) ----------------------------------------------------------------------
_PLOT_PX = 2000  # envelope columns per trace: more than the figure's pixels across
_DPI = 120
# (column, axis label, scale to the plotted unit) of the panels.
_RUN_PANELS = (
    (("reference", "hub_angle", "tip_angle"), "angle [rad]", 1.0),
    (("tip_deflection",), "tip deflection [mm]", 1e3),
    (("torque", "torque_requested"), "torque [N m]", 1.0),
)
_COMPARE_PANELS = (
    ("hub_angle", "hub angle [rad]", 1.0),
    ("tip_angle", "tip angle [rad]", 1.0),
    ("tip_deflection", "tip deflection [mm]", 1e3),
    ("torque", "torque [N m]", 1.0),
)
_STYLE = {
    "reference": {"color": "black", "linestyle": "--", "linewidth": 1.2, "label": "reference"},
    "hub_angle": {"color": "tab:blue", "linewidth": 1.2, "label": "hub angle θ"},
    "tip_angle": {"color": "tab:red", "linewidth": 1.2, "label": "tip angle (estimate)"},
    "tip_deflection": {"color": "tab:green", "linewidth": 1.0, "label": "tip deflection ŵ(L)"},
    "torque": {"color": "tab:purple", "linewidth": 1.0, "label": "torque applied"},
    "torque_requested": {"color": "tab:orange", "linewidth": 0.8, "linestyle": ":",
                         "label": "torque requested"},
}  # fmt: skip


def _trace(run: RunData, columns: Sequence[str]) -> tuple[FloatArray, dict[str, FloatArray]]:
    """Time [s from the first row] and values of ``columns``: every row of a short run, the
    min/max envelope drawn as a zig-zag (t, min), (t, max) for a long one."""
    env = envelope(run, list(columns), px=_PLOT_PX)
    if not env.decimated:
        return env.t, {c: env.traces[c]["values"] for c in columns}
    t = np.repeat(env.t, 2)
    out = {}
    for c in columns:
        zig = np.empty(t.shape)
        zig[0::2] = env.traces[c]["min"]
        zig[1::2] = env.traces[c]["max"]
        out[c] = zig
    return t, out


def _step_time(run: RunData) -> float:
    """The reference step's time [s from the run's first row], 0 when there is none."""
    ref = run.reference
    if ref.get("kind") in ("step", "square", "trapezoid", "minimum_jerk"):
        return float(ref.get("start") or 0.0)
    return 0.0


def _reference_text(ref: dict[str, object]) -> str:
    kind = ref.get("kind", "?")
    if "amplitude" in ref and isinstance(ref["amplitude"], int | float):
        text = f"{kind} {ref['amplitude']:.3g} rad"
        if isinstance(ref.get("frequency_hz"), int | float):
            text += f" at {ref['frequency_hz']:.3g} Hz"
        return text
    return str(kind)


def _mark_events(ax: Axes, run: RunData, shift: float) -> None:
    """Dotted vertical lines where the gains, controller or reference changed."""
    for ev in run.events_timeline():
        if ev["kind"] in ("gains", "controller", "reference") and ev.get("t_s") is not None:
            ax.axvline(ev["t_s"] - shift, color="0.5", linestyle=":", linewidth=0.8)


def _finish(fig: Figure, axes: Sequence[Axes], xlabel: str) -> None:
    for ax in axes:
        ax.grid(True, alpha=0.3)
        handles, labels = ax.get_legend_handles_labels()
        # The runs first, the note on what dashed lines are last.
        order = sorted(range(len(labels)), key=lambda k: labels[k].startswith("reference ("))
        ax.legend([handles[k] for k in order], [labels[k] for k in order],
                  loc="best", fontsize=8, framealpha=0.8)  # fmt: skip
    axes[-1].set_xlabel(xlabel)
    fig.align_ylabels(axes)


def run_figure(run: RunData) -> Figure:
    """One run: angles with the reference, tip deflection, torque; gain changes marked."""
    fig = Figure(figsize=(8.0, 7.0), dpi=_DPI, layout="constrained")
    axes = fig.subplots(len(_RUN_PANELS), 1, sharex=True)
    wanted = [c for cols, _, _ in _RUN_PANELS for c in cols if c in run.fields]
    t, values = _trace(run, wanted)
    for ax, (cols, ylabel, scale) in zip(axes, _RUN_PANELS, strict=True):
        for c in cols:
            if c in values:
                ax.plot(t, scale * values[c], **_STYLE[c])
        ax.set_ylabel(ylabel)
        _mark_events(ax, run, 0.0)
    _finish(fig, axes, "time from run start [s]")
    changes = len(run.gain_history()) - 1
    extra = f", {changes} gain change{'s' if changes != 1 else ''}" if changes else ""
    fig.suptitle(
        f"Run {run.run_id}: {controller_text(run.controller)}\n"
        f"reference {_reference_text(run.reference)}{extra}",
        fontsize=11,
    )
    return fig


def compare_figure(runs: Sequence[RunData], *, align: Align = "start") -> Figure:
    """2–6 runs overlaid: hub and tip angle, tip deflection, torque on shared axes; each run's
    reference dashed in its colour. ``align="step"`` puts every reference step at t = 0."""
    fig = Figure(figsize=(9.0, 9.0), dpi=_DPI, layout="constrained")
    axes = fig.subplots(len(_COMPARE_PANELS), 1, sharex=True)
    colours = [f"C{k}" for k in range(10)]
    for k, run in enumerate(runs):
        colour = colours[k % len(colours)]
        shift = _step_time(run) if align == "step" else 0.0
        cols = [c for c, _, _ in _COMPARE_PANELS if c in run.fields]
        if "reference" in run.fields:
            cols.append("reference")
        t, values = _trace(run, cols)
        t = t - shift
        for ax, (c, _, scale) in zip(axes, _COMPARE_PANELS, strict=True):
            if c in values:
                ax.plot(t, scale * values[c], color=colour, linewidth=1.1, label=run.label())
            if c in ("hub_angle", "tip_angle") and "reference" in values:
                # One legend entry says what dashed means; the colour says whose it is.
                label = "reference (dashed, run colour)" if k == 0 else "_nolegend_"
                ax.plot(t, values["reference"], color=colour, linestyle="--", linewidth=0.8,
                        alpha=0.7, label=label)  # fmt: skip
    for ax, (_, ylabel, _) in zip(axes, _COMPARE_PANELS, strict=True):
        ax.set_ylabel(ylabel)
    xlabel = "time from the reference step [s]" if align == "step" else "time from run start [s]"
    _finish(fig, axes, xlabel)
    ids = ", ".join(str(r.run_id) for r in runs)
    fig.suptitle(f"Runs {ids} compared", fontsize=11)
    return fig


def figure_png(fig: Figure) -> bytes:
    """The figure as PNG bytes."""
    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=_DPI)
    return buf.getvalue()


def write_plot(run_dirs: Sequence[Path], out_path: Path, *, align: Align = "start") -> Path:
    """One run's figure, or the overlay of several, as a PNG at ``out_path`` (the CLI)."""
    runs = [open_run(p) for p in run_dirs]
    if not runs:
        raise ValueError("give at least one run")
    fig = run_figure(runs[0]) if len(runs) == 1 else compare_figure(runs, align=align)
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_bytes(figure_png(fig))
    return out_path
