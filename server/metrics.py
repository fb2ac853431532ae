"""Metrics of a run given as rows of the sample schema (recorded or simulated).

Stands in for ``controlcore.analysis.run_metrics`` until that lands (issue 15: the only
metrics function); then this module goes and its callers call that one.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from controlcore import analysis

from .recorder import json_safe

__all__ = ["run_metrics"]


def run_metrics(
    fields: Sequence[str], data: np.ndarray, reference: dict[str, Any]
) -> dict[str, Any]:
    """Metrics of a recorded run (via ``controlcore.analysis`` when it is there).

    Always: sample count, duration, peak torque, peak tip deflection, RMS tracking error of the
    hub angle, loop timing over the run. Step references add the step metrics of the hub and
    tip angles; sine/square references add tracking metrics at the reference frequency.
    """
    idx = {name: k for k, name in enumerate(fields)}
    out: dict[str, Any] = {"n_samples": int(data.shape[0])}
    if data.shape[0] < 2:
        return out
    running = data[:, idx["mode"]] == 1 if "mode" in idx else np.ones(data.shape[0], bool)
    if running.sum() >= 2:
        data = data[running]
    col = {name: data[:, k] for name, k in idx.items()}
    t = col["t"] - col["t"][0]
    out["duration_s"] = float(t[-1] + (t[1] - t[0]))
    out["peak_torque_nm"] = float(np.max(np.abs(col["torque"])))
    out["peak_tip_deflection_m"] = float(np.max(np.abs(col["tip_deflection"])))
    err = col["reference"] - col["hub_angle"]
    out["rms_tracking_error_rad"] = float(np.sqrt(np.mean(err**2)))
    out["final_hub_angle_rad"] = float(col["hub_angle"][-1])
    out["final_tip_angle_rad"] = float(col["tip_angle"][-1])
    if "period_error" in col:
        pe = np.abs(col["period_error"])
        out["timing"] = {
            "period_error_p50_s": float(np.percentile(pe, 50)),
            "period_error_p99_s": float(np.percentile(pe, 99)),
            "period_error_max_s": float(pe.max()),
            "exec_time_p50_s": float(np.percentile(col["exec_time"], 50)),
            "exec_time_p99_s": float(np.percentile(col["exec_time"], 99)),
        }
    kind = reference.get("kind")
    try:
        if kind == "step":
            target = float(reference.get("offset", 0.0)) + float(reference["amplitude"])
            start = float(reference.get("start", 0.0))
            initial = float(reference.get("offset", 0.0))
            if target != initial:
                for name in ("hub_angle", "tip_angle"):
                    m = analysis.step_metrics(
                        t, col[name], target, initial=initial, t_step=start,
                        torque=col["torque"], tip_deflection=col["tip_deflection"],
                    )  # fmt: skip
                    out[f"step_{name}"] = m.to_dict()
        elif kind in ("sine", "square") and "frequency_hz" in reference:
            start = float(reference.get("start", 0.0))
            m = analysis.tracking_metrics(
                t, col["reference"], col["hub_angle"],
                frequency_hz=float(reference["frequency_hz"]), t_from=start,
            )  # fmt: skip
            out["tracking_hub_angle"] = m.to_dict()
    except (ValueError, KeyError, TypeError, FloatingPointError) as exc:
        out["metrics_error"] = str(exc)
    return json_safe(out)
