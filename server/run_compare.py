"""Side-by-side metrics of 2–6 recorded runs (``GET /api/runs/compare``, the overlay's table).

Each run is measured by ``controlcore.analysis.run_metrics`` (the one metrics function, as
for the recorder's metadata) over its RUNNING rows (``mode == 1``), time from the first of
them. Step-like references give the tip angle's rise time (10 → 90 % of the move), settling
time (last exit from a ±2 % band) and overshoot; every run gives peak tip deflection, peak
torque and the RMS tracking error of tip and hub against the reference. Beside them: the
controller with its initial gains and their changes during the run, the reference, and the rig
(with the rig parameters that differ between the runs compared).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from .recorder import json_safe
from .run_data import RunData, controller_text

__all__ = ["COMPARE_ROWS", "run_table_entry", "compare_runs", "MIN_RUNS", "MAX_RUNS"]

MIN_RUNS, MAX_RUNS = 2, 6
SETTLING_BAND = 0.02  # [-] of the move: analysis.step_metrics' default band

#: (key, label, unit) of each table row, in display order.
COMPARE_ROWS: tuple[tuple[str, str, str], ...] = (
    ("rise_time_s", "rise time, tip (10-90 %)", "s"),
    ("settling_time_s", "settling time, tip (2 %)", "s"),
    ("overshoot_pct", "overshoot, tip", "%"),
    ("peak_tip_deflection_m", "peak tip deflection", "m"),
    ("peak_torque_nm", "peak torque", "N m"),
    ("rms_tracking_error_tip_rad", "tracking rms, tip", "rad"),
    ("rms_tracking_error_hub_rad", "tracking rms, hub", "rad"),
    ("duration_s", "duration", "s"),
)
_SIGNALS = ("t", "mode", "hub_angle", "tip_angle", "tip_deflection", "torque", "reference")


def _finite(v: Any) -> float | None:
    return float(v) if isinstance(v, int | float) and math.isfinite(v) else None


def run_metrics_of(run: RunData) -> dict[str, Any]:
    """The table's metrics of one run (None where a metric does not apply), from
    ``controlcore.analysis.run_metrics``: the metrics the recorder stores, so the table and
    the Runs panel agree."""
    from controlcore.analysis import run_metrics
    from controlcore.experiment import RunResult

    names = [n for n in _SIGNALS if n in run.fields]
    cols = run.columns(names)
    rows = np.column_stack([cols[n] for n in names])
    if rows.shape[0] < 2:  # nothing recorded (yet): nothing to measure
        return {**dict.fromkeys(k for k, _, _ in COMPARE_ROWS), "n_samples": int(rows.shape[0])}
    m = run_metrics(RunResult.from_rows(names, rows, reference=run.reference, metrics=False))
    step = m.get("step_tip_angle") or {}
    tracking = m.get("tracking_tip_angle") or {}
    out: dict[str, Any] = {
        "n_samples": m.get("n_samples"),
        "duration_s": _finite(m.get("duration_s")),
        "rise_time_s": _finite(step.get("rise_time")),
        "settling_time_s": _finite(step.get("settling_time")),
        "overshoot_pct": _finite(step.get("overshoot")),
        "settled": step.get("settled"),
        "peak_tip_deflection_m": _finite(m.get("peak_tip_deflection_m")),
        "peak_torque_nm": _finite(m.get("peak_torque_nm")),
        "rms_tracking_error_hub_rad": _finite(m.get("rms_tracking_error_rad")),
        "rms_tracking_error_tip_rad": _finite(tracking.get("rms_error")),
        "signal": "tip_angle",
    }
    if out["rms_tracking_error_tip_rad"] is None and rows.shape[0] >= 2:
        # run_metrics gives the tip's RMS for periodic references only; over the same RUNNING
        # rows it is one line.
        keep = cols["mode"] == 1 if "mode" in cols else np.ones(rows.shape[0], bool)
        keep = keep if keep.sum() >= 2 else np.ones(rows.shape[0], bool)
        err = cols["reference"][keep] - cols["tip_angle"][keep]
        out["rms_tracking_error_tip_rad"] = float(np.sqrt(np.mean(err**2)))
    if "metrics_error" in m:
        out["metrics_error"] = m["metrics_error"]
    return out


def _rig(run: RunData) -> dict[str, Any]:
    model = run.meta.get("model") or {}
    params = model.get("params") or {}
    backend = run.meta.get("backend") or {}
    actuator = model.get("actuator") or {}
    return {
        "name": params.get("name"),
        "backend": backend.get("name") or model.get("backend"),
        "realtime": backend.get("realtime"),
        "n_modes": model.get("n_modes"),
        "payload_mass_kg": params.get("payload_mass"),
        "beam_length_m": params.get("beam_length"),
        "actuator_delay_s": actuator.get("delay_s"),
        "gauge_noise_v": model.get("gauge_noise_v"),
        "rate_hz": run.meta.get("rate_hz"),
    }


def _flat(value: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(value, dict):
        out: dict[str, Any] = {}
        for k, v in value.items():
            out.update(_flat(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    return {prefix: value}


def run_table_entry(run: RunData) -> dict[str, Any]:
    """One run's column of the table: identity, controller, reference, rig and metrics."""
    changes = [h for h in run.gain_history()[1:]]
    return {
        "id": run.run_id,
        "label": run.label(),
        "status": run.meta.get("status"),
        "operator": run.meta.get("operator"),
        "started_at": run.meta.get("started_at"),
        "end_reason": run.meta.get("end_reason"),
        "controller": run.controller.get("name"),
        "controller_text": controller_text(run.controller),
        "gains": run.controller.get("gains") or {},
        "gain_changes": changes,
        "reference": run.reference,
        "rig": _rig(run),
        "metrics": run_metrics_of(run),
    }


def compare_runs(runs: Sequence[RunData]) -> dict[str, Any]:
    """The side-by-side table of ``runs`` (2–6): ``runs`` (one entry per run), ``rows`` (one
    per metric with a value per run, in run order) and ``rig_differences`` (the model
    parameters that are not the same in every run, with each run's value)."""
    if not MIN_RUNS <= len(runs) <= MAX_RUNS:
        raise ValueError(f"compare takes {MIN_RUNS}-{MAX_RUNS} runs, got {len(runs)}")
    entries = [run_table_entry(r) for r in runs]
    rows = [
        {
            "key": key,
            "label": label,
            "unit": unit,
            "values": [e["metrics"].get(key) for e in entries],
        }  # fmt: skip
        for key, label, unit in COMPARE_ROWS
    ]
    flats = [_flat(r.meta.get("model") or {}) for r in runs]
    keys = sorted(set().union(*flats))
    differences = {
        k: [f.get(k) for f in flats] for k in keys if len({repr(f.get(k)) for f in flats}) > 1
    }
    return json_safe(
        {
            "ids": [e["id"] for e in entries],
            "runs": entries,
            "rows": rows,
            "rig_differences": differences,
            "definitions": {
                "window": "RUNNING rows (mode == 1), time from the first of them",
                "rise_time_s": "tip angle, 10 % to 90 % of the step (interpolated); step, "
                "ramp, trapezoid and minimum-jerk references",
                "settling_time_s": f"tip angle, last exit from ±{SETTLING_BAND:.0%} of the step",
                "overshoot_pct": "tip angle's peak past the target, % of the step",
                "rms_tracking_error_tip_rad": "sqrt(mean((reference - tip_angle)^2))",
            },
        }
    )
