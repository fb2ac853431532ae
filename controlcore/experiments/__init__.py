"""Presets that rerun the paper's Figs. 7–11 in simulation.

``run_preset(name, out_dir)`` runs one preset, writes ``<name>.json`` (the metrics, the paper's
reported figures, the setup with gains in SI) into ``out_dir`` and returns the metrics; given
a ``plot`` callable (``server.plots.write_preset_figure``) it also has the figure drawn to
``<name>.png`` (controlcore imports no matplotlib). ``PRESETS`` maps each name to a
:class:`Preset` (description, the paper's values, the function, the kind of figure).
``SPECS`` holds the experiments behind them, which ``flexlab simulate --preset`` runs too. The
``flexlab reproduce`` CLI is a thin wrapper around these.

===================== ==========================================================================
name                  what
===================== ==========================================================================
fig7_open_loop_bending  tip deflection with the hub on a position servo (servo-held hub rig)
fig8_fft                its spectrum: 1.95 / 8.81 / 17.6 Hz against the paper's 1.98 / 8.6 / 19.07
fig8_hub_free_fft       comparison: hub free, the system modes 9.37 / 21.9 / 47.3 Hz
fig9_passivity_step     passivity-based PID, 1.57 rad step
fig10_passivity_sine    passivity-based PID tracking 0.2617·sin(2t)
fig11_strain_feedback_step  strain feedback, 1.57 rad step
===================== ==========================================================================
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from ..analysis import json_ready
from .presets import (
    FIG10_GAINS,
    SERVO_DAMPING,
    SERVO_HUB_INERTIA,
    SERVO_STIFFNESS,
    SPECS,
    PresetOutput,
    fig7_open_loop_bending,
    fig8_fft,
    fig8_hub_free_fft,
    fig9_passivity_step,
    fig10_passivity_sine,
    fig11_strain_feedback_step,
    servo_held_hub_frequencies,
    servo_held_hub_params,
)

__all__ = [
    "Preset",
    "PRESETS",
    "SPECS",
    "FIG10_GAINS",
    "FigureKind",
    "PlotFn",
    "run_preset",
    "run_preset_output",
    "run_all",
    "PresetOutput",
    "SERVO_HUB_INERTIA",
    "SERVO_STIFFNESS",
    "SERVO_DAMPING",
    "servo_held_hub_params",
    "servo_held_hub_frequencies",
]


#: How a preset's figure is drawn (``server.plots`` has one drawer per kind).
FigureKind = Literal["bending", "spectrum", "step", "step_strain", "tracking"]
#: Draws a preset's figure: (preset, its output, the PNG path) -> None.
PlotFn = Callable[["Preset", PresetOutput, Path], None]


@dataclass(frozen=True)
class Preset:
    """One reproducible figure."""

    name: str
    figure: str  # the paper's figure it reruns
    description: str
    function: Callable[..., PresetOutput]
    default_duration_s: float
    paper: dict[str, Any] = field(default_factory=dict)  # what the paper reports
    figure_kind: FigureKind = "step"


PRESETS: dict[str, Preset] = {
    p.name: p
    for p in (
        Preset(
            "fig7_open_loop_bending",
            "Fig. 7",
            "tip deflection with the hub held by a position servo (servo-held hub rig)",
            fig7_open_loop_bending,
            10.0,
            {"peak_tip_deflection_m": 0.150},
            "bending",
        ),
        Preset(
            "fig8_fft",
            "Fig. 8",
            "amplitude spectrum of the Fig. 7 tip deflection, three peaks",
            fig8_fft,
            10.0,
            {"peak_frequencies_hz": [1.98, 8.6, 19.07]},
            "spectrum",
        ),
        Preset(
            "fig8_hub_free_fft",
            "Fig. 8 (comparison)",
            "spectrum after a torque pulse on the free hub: the system modes",
            fig8_hub_free_fft,
            10.0,
            {"peak_frequencies_hz": [1.98, 8.6, 19.07]},
            "spectrum",
        ),
        Preset(
            "fig9_passivity_step",
            "Fig. 9",
            "passivity-based PID, 1.57 rad step (PHYSICS.md §5 SI gains)",
            fig9_passivity_step,
            4.0,
            {"settling_time_s": 2.0, "peak_tip_deflection_m": 0.080},
        ),
        Preset(
            "fig10_passivity_sine",
            "Fig. 10",
            "passivity-based PID tracking 0.2617 sin(2t) rad, modal weights 3",
            fig10_passivity_sine,
            20.0,
            {"max_error_rad": 0.015, "error_percent": 5.6, "phase_lag": "small"},
            "tracking",
        ),
        Preset(
            "fig11_strain_feedback_step",
            "Fig. 11",
            "linear strain feedback kp 3, kv 1.2, g 1: 1.57 rad step",
            fig11_strain_feedback_step,
            4.0,
            {"settling_time_s": 1.0, "overshoot_percent": 0.0},
            "step_strain",
        ),
    )
}


def run_preset(
    name: str,
    out_dir: str | Path,
    *,
    duration: float | None = None,
    plot: PlotFn | None = None,
) -> dict[str, Any]:
    """Run one preset; write ``<name>.json`` (and, with ``plot``, ``<name>.png``) into
    ``out_dir``.

    ``duration`` [s] overrides the preset's length (e.g. short runs in tests). Returns the
    metrics (JSON-ready). Raises ``KeyError`` for an unknown preset.
    """
    preset, output = _run(name, duration)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    doc: dict[str, Any] = {
        "preset": name,
        "figure": preset.figure,
        "description": preset.description,
        "paper": preset.paper,
        "setup": output.setup,
        "metrics": output.metrics,
    }
    if plot is not None:
        png = out / f"{name}.png"
        plot(preset, output, png)
        doc["png"] = png.name
    (out / f"{name}.json").write_text(json.dumps(json_ready(doc), indent=2, allow_nan=False) + "\n")
    return output.metrics


def run_preset_output(name: str, *, duration: float | None = None) -> tuple[Preset, PresetOutput]:
    """Run one preset and return it with its output (metrics, setup, the run, extras)."""
    return _run(name, duration)


def _run(name: str, duration: float | None) -> tuple[Preset, PresetOutput]:
    try:
        preset = PRESETS[name]
    except KeyError:
        raise KeyError(f"unknown preset {name!r}; choose from {sorted(PRESETS)}") from None
    dur = preset.default_duration_s if duration is None else float(duration)
    if not (math.isfinite(dur) and 0 < dur <= 600):
        raise ValueError(f"duration must be in (0, 600] s, got {duration}")
    return preset, preset.function(dur)


def run_all(out_dir: str | Path, *, plot: PlotFn | None = None) -> dict[str, dict[str, Any]]:
    """Run every preset into ``out_dir``; name → metrics."""
    return {name: run_preset(name, out_dir, plot=plot) for name in PRESETS}
