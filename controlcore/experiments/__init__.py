"""Presets that rerun the paper's Figs. 7–11 in simulation.

``run_preset(name, out_dir)`` runs one preset, writes ``<name>.png`` and ``<name>.json`` (the
metrics, the paper's reported figures, the setup with gains in SI) into ``out_dir`` and returns
the metrics. ``PRESETS`` maps each name to a :class:`Preset` (description, the paper's values,
the function). The ``flexlab reproduce`` CLI is a thin wrapper around these.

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
from typing import Any

from .presets import (
    SERVO_DAMPING,
    SERVO_HUB_INERTIA,
    SERVO_STIFFNESS,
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
    "run_preset",
    "run_all",
    "PresetOutput",
    "SERVO_HUB_INERTIA",
    "SERVO_STIFFNESS",
    "SERVO_DAMPING",
    "servo_held_hub_params",
    "servo_held_hub_frequencies",
]


@dataclass(frozen=True)
class Preset:
    """One reproducible figure."""

    name: str
    figure: str  # the paper's figure it reruns
    description: str
    function: Callable[..., PresetOutput]
    default_duration_s: float
    paper: dict[str, Any] = field(default_factory=dict)  # what the paper reports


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
        ),
        Preset(
            "fig8_fft",
            "Fig. 8",
            "amplitude spectrum of the Fig. 7 tip deflection, three peaks",
            fig8_fft,
            10.0,
            {"peak_frequencies_hz": [1.98, 8.6, 19.07]},
        ),
        Preset(
            "fig8_hub_free_fft",
            "Fig. 8 (comparison)",
            "spectrum after a torque pulse on the free hub: the system modes",
            fig8_hub_free_fft,
            10.0,
            {"peak_frequencies_hz": [1.98, 8.6, 19.07]},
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
        ),
        Preset(
            "fig11_strain_feedback_step",
            "Fig. 11",
            "linear strain feedback kp 3, kv 1.2, g 1: 1.57 rad step",
            fig11_strain_feedback_step,
            4.0,
            {"settling_time_s": 1.0, "overshoot_percent": 0.0},
        ),
    )
}


def run_preset(
    name: str, out_dir: str | Path, *, duration: float | None = None, dpi: int = 110
) -> dict[str, Any]:
    """Run one preset; write ``<name>.png`` and ``<name>.json`` into ``out_dir``.

    ``duration`` [s] overrides the preset's length (e.g. short runs in tests). Returns the
    metrics (JSON-ready). Raises ``KeyError`` for an unknown preset.
    """
    try:
        preset = PRESETS[name]
    except KeyError:
        raise KeyError(f"unknown preset {name!r}; choose from {sorted(PRESETS)}") from None
    dur = preset.default_duration_s if duration is None else float(duration)
    if not (math.isfinite(dur) and 0 < dur <= 600):
        raise ValueError(f"duration must be in (0, 600] s, got {duration}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    result = preset.function(dur)
    png = out / f"{name}.png"
    result.figure.savefig(png, dpi=dpi)
    doc = {
        "preset": name,
        "figure": preset.figure,
        "description": preset.description,
        "paper": preset.paper,
        "setup": result.setup,
        "metrics": result.metrics,
        "png": png.name,
    }
    (out / f"{name}.json").write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n")
    return result.metrics


def run_all(out_dir: str | Path) -> dict[str, dict[str, Any]]:
    """Run every preset into ``out_dir``; name → metrics."""
    return {name: run_preset(name, out_dir) for name in PRESETS}
