"""Figures drawn with matplotlib's Agg backend (no display, no pyplot state: safe in threads).

Recorded runs (``GET /api/runs/{id}/plot.png``, ``/api/runs/compare.png``, ``flexlab plot``):
``run_figure`` draws one run against its reference, ``compare_figure`` overlays 2–6 runs on
shared axes, time-aligned at the run start or at the reference step. Long runs are drawn from
their min/max envelope at a few samples per output pixel (``server.envelopes``), which looks
the same as every sample and keeps a 600 s run fast.

The paper presets (``flexlab reproduce``; section "paper presets (H1)" at the end, kept apart):
``write_preset_figure`` draws a ``controlcore.experiments`` preset's output by its
``figure_kind`` and ``reproduce_preset`` runs one and writes its JSON and PNG.
"""

from __future__ import annotations

import io
import textwrap
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from controlcore.experiment import RunResult
from controlcore.experiments import Preset, PresetOutput, run_preset

from .envelopes import envelope
from .run_data import RunData, controller_text, open_run

__all__ = [
    "run_figure",
    "compare_figure",
    "figure_png",
    "write_plot",
    "Align",
    "step_figure",
    "bending_figure",
    "spectrum_figure",
    "preset_figure",
    "write_preset_figure",
    "reproduce_preset",
]

FloatArray = npt.NDArray[np.float64]
Align = Literal["start", "step"]

# --- recorded runs (H7) ----------------------------------------------------------------------
_PLOT_PX = 2000  # envelope columns per trace: more than the figure's pixels across
_DPI = 120
_TITLE_CHARS = 90  # [characters] a suptitle line on the 8-inch run figure
_LEGEND_CHARS = 60  # [characters] a legend entry in one of the two columns of 9 inches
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


def _wrap(text: str, width: int) -> str:
    """Long gain strings on several lines: a legend or title never outgrows the figure."""
    return "\n".join(textwrap.wrap(text, width, break_on_hyphens=False)) or text


def _finish(fig: Figure, axes: Sequence[Axes], xlabel: str) -> None:
    for ax in axes:
        ax.grid(True, alpha=0.3)
        handles, labels = ax.get_legend_handles_labels()
        if handles:
            ax.legend(handles, labels, loc="best", fontsize=8, framealpha=0.8)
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
        _wrap(f"Run {run.run_id}: {controller_text(run.controller)}", _TITLE_CHARS)
        + f"\nreference {_reference_text(run.reference)}{extra}",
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
                ax.plot(t, scale * values[c], color=colour, linewidth=1.1)
            if c in ("hub_angle", "tip_angle") and "reference" in values:
                ax.plot(t, values["reference"], color=colour, linestyle="--", linewidth=0.8,
                        alpha=0.7)  # fmt: skip
    for ax, (_, ylabel, _) in zip(axes, _COMPARE_PANELS, strict=True):
        ax.set_ylabel(ylabel)
    xlabel = "time from the reference step [s]" if align == "step" else "time from run start [s]"
    _finish(fig, axes, xlabel)
    # One legend for the figure, under the axes: a run's full gain string wraps there instead
    # of covering a panel or pushing the axes aside. The colour says whose line it is.
    handles = [
        Line2D([], [], color=colours[k % len(colours)], linewidth=1.6) for k in range(len(runs))
    ]
    labels = [_wrap(r.label(), _LEGEND_CHARS) for r in runs]
    handles.append(Line2D([], [], color="0.3", linestyle="--", linewidth=0.8))
    labels.append("reference (dashed, in the run's colour)")
    fig.legend(handles, labels, loc="outside lower center", ncols=2, fontsize=8, frameon=False)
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


# --- paper presets (H1) ---------------------------------------------------------------------
def step_figure(res: RunResult, title: str, *, strain_volts: float | None = None) -> Figure:
    """Reference, true tip and hub angles; tip deflection (or gauge 1 in volts); torque."""
    fig = Figure(figsize=(8, 8), layout="constrained")
    ax = fig.subplots(3, 1, sharex=True)
    ax[0].plot(res.t, res["reference"], "b-", lw=1, label="reference")
    ax[0].plot(res.t, res["true_tip_angle"], "r-", lw=1, label="tip angle")
    ax[0].plot(res.t, res["true_hub_angle"], "k--", lw=0.8, label="hub angle")
    ax[0].set_ylabel("angle [rad]")
    ax[0].legend(loc="lower right")
    ax[0].set_title(title)
    if strain_volts is None:
        ax[1].plot(res.t, res["true_tip_deflection"] * 1e3, "r-", lw=1)
        ax[1].set_ylabel("tip deflection [mm]")
    else:
        ax[1].plot(res.t, res["strain_0"] * strain_volts, "r-", lw=1)
        ax[1].set_ylabel("gauge 1 output [V]")
    ax[2].plot(res.t, res["torque"], "k-", lw=0.8)
    ax[2].set_ylabel("torque [N m]")
    ax[2].set_xlabel("time [s]")
    for a in ax:
        a.grid(True, alpha=0.3)
    return fig


def bending_figure(res: RunResult, title: str) -> Figure:
    """Hub angle against the servo set-point, and the tip deflection (Fig. 7)."""
    fig = Figure(figsize=(8, 6), layout="constrained")
    ax = fig.subplots(2, 1, sharex=True)
    ax[0].plot(res.t, res["true_hub_angle"], "k-", lw=1, label="hub angle")
    ax[0].plot(res.t, res["reference"], "b--", lw=0.8, label="servo set-point")
    ax[0].set_ylabel("angle [rad]")
    ax[0].legend(loc="lower right")
    ax[0].set_title(title)
    n = sum(1 for name in res.names if name.startswith("true_q_"))
    ax[1].plot(res.t, res["true_tip_deflection"] * 1e3, "b-", lw=1, label=f"simulated ({n} modes)")
    ax[1].set_ylabel("tip deflection [mm]")
    ax[1].set_xlabel("time [s]")
    for a in ax:
        a.grid(True, alpha=0.3)
    return fig


def spectrum_figure(extras: dict[str, Any], title: str) -> Figure:
    """Semilog amplitude spectrum with its peaks annotated, the paper's peaks dotted red."""
    spec, peaks = extras["spectrum"], extras["peaks"]
    fig = Figure(figsize=(8, 4.5), layout="constrained")
    ax = fig.subplots()
    keep = spec.frequencies_hz <= extras.get("plot_max_hz", spec.frequencies_hz[-1])
    ax.semilogy(spec.frequencies_hz[keep], spec.amplitude[keep] * 1e3, "b-", lw=1)
    for p in peaks:
        ax.annotate(
            f"{p.frequency_hz:.2f} Hz",
            (p.frequency_hz, p.amplitude * 1e3),
            textcoords="offset points",
            xytext=(4, 6),
        )
    for f in extras.get("paper_peaks_hz", []):
        ax.axvline(f, color="r", ls=":", lw=0.8)
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("tip deflection amplitude [mm]")
    ax.set_title(title)
    ax.grid(True, alpha=0.3, which="both")
    return fig


_TITLES = {
    "fig7_open_loop_bending": "Fig. 7 (sim): tip deflection with the hub on a position servo",
    "fig8_fft": "Fig. 8 (sim): spectrum, hub on a servo (red dotted: the paper's peaks)",
    "fig8_hub_free_fft": "Hub free (0.5 N m, 50 ms pulse): the system modes, not Fig. 8's",
    "fig9_passivity_step": "Fig. 9 (sim): passivity-based PID, 1.57 rad step",
    "fig10_passivity_sine": "Fig. 10 (sim): passivity-based PID tracking 0.2617 sin(2t)",
    "fig11_strain_feedback_step": "Fig. 11 (sim): strain feedback, 1.57 rad step",
}


def preset_figure(preset: Preset, output: PresetOutput) -> Figure:
    """The figure of one preset's output, by its ``figure_kind``."""
    title = _TITLES.get(preset.name, f"{preset.figure} (sim): {preset.description}")
    drawers: dict[str, Callable[[], Figure]] = {
        "bending": lambda: bending_figure(output.result, title),
        "spectrum": lambda: spectrum_figure(output.extras, title),
        "step": lambda: step_figure(output.result, title),
        "tracking": lambda: step_figure(output.result, title),
        "step_strain": lambda: step_figure(
            output.result, title, strain_volts=output.extras.get("strain_volts")
        ),
    }
    return drawers[preset.figure_kind]()


def write_preset_figure(preset: Preset, output: PresetOutput, path: Path, dpi: int = 110) -> None:
    """Draw a preset's figure to ``path`` (PNG). The ``plot`` of ``run_preset``."""
    preset_figure(preset, output).savefig(path, dpi=dpi)


def reproduce_preset(
    name: str, out_dir: str | Path, *, duration: float | None = None
) -> dict[str, Any]:
    """Run a paper preset and write ``<name>.json`` and ``<name>.png``; returns its metrics."""
    return run_preset(name, out_dir, duration=duration, plot=write_preset_figure)
