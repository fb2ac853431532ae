"""Shared helpers of the lab scripts: experiment specs, step summaries, margins, API calls.

The labs run the product's own pipeline: ``controlcore.experiment.run_experiment`` (the real
control loop on the simulated rig, 1 ms transport delay by default) and
``controlcore.analysis.margins`` (the sampled closed loop's eigenvalues). Where a question is
about the HTTP API, ``api_call`` asks a running server (``--url``).
"""

from __future__ import annotations

import json
import math
import sys
from typing import Any

import numpy as np

from controlcore.analysis import margins
from controlcore.controllers import make_controller, preset_gains
from controlcore.experiment import RunResult, run_experiment
from controlcore.model import FlexLinkModel
from controlcore.simrig import DEFAULT_TRANSPORT_DELAY_S

RATE_HZ = 1000.0
TORQUE_LIMIT_NM = 5.0


def gains_of(name: str, preset: str | None = None, **changes: Any) -> dict[str, Any]:
    """A full gain set: the preset's (``"paper"``, ``"robust"``) or the defaults, plus changes."""
    gains = dict(preset_gains(name, preset)) if preset else {}
    gains.update(changes)
    return gains


def step_spec(
    name: str,
    gains: dict[str, Any],
    *,
    amplitude_rad: float = 1.57,
    duration_s: float = 2.0,
    delay_s: float | None = None,
    n_modes: int | None = None,
) -> dict[str, Any]:
    """The JSON of a step experiment (what ``POST /api/simulate`` and ``flexlab simulate``
    take). ``delay_s`` None keeps the rig's default (1 ms); ``n_modes`` None its 5 modes."""
    rig: dict[str, Any] = {}
    if delay_s is not None:
        rig["actuator"] = {"delay_s": delay_s}
    if n_modes is not None:
        rig["n_modes"] = n_modes
    return {
        "controller": {"name": name, "gains": gains},
        "reference": {"kind": "step", "amplitude": amplitude_rad},
        "duration_s": duration_s,
        "rig": rig,
    }


def summarise(result: RunResult, tail_s: float = 0.2) -> dict[str, Any]:
    """What the labs ask about one run: the supervisor's verdict, the true tip angle's step
    metrics, the peak true tip deflection, and the torque over the last ``tail_s`` seconds."""
    m = result.metrics
    step = m.get("step_true_tip_angle") or m.get("step_tip_angle") or {}
    torque = np.asarray(result["torque"], dtype=float)
    tail = torque[-max(1, int(tail_s * RATE_HZ)) :]
    return {
        "mode_at_end": result.meta.get("mode"),
        "reason": result.meta.get("reason"),
        "duration_run_s": float(len(result.t)) / RATE_HZ,
        "settling_time_s": step.get("settling_time"),
        "rise_time_s": step.get("rise_time"),
        "overshoot": step.get("overshoot"),
        "final_tip_angle_rad": step.get("final_value"),
        "peak_tip_deflection_m": m.get("peak_true_tip_deflection_m"),
        "peak_hub_angle_rad": float(np.max(result["true_hub_angle"])),
        "peak_torque_nm": float(np.max(np.abs(torque))) if torque.size else None,
        "tail_torque_rms_nm": float(np.sqrt(np.mean(tail**2))) if tail.size else None,
        "saturated_fraction": float(np.mean(np.abs(torque) >= 0.999 * TORQUE_LIMIT_NM))
        if torque.size
        else None,
    }


def run_step(name: str, gains: dict[str, Any], **kw: Any) -> dict[str, Any]:
    """Run ``step_spec(name, gains, **kw)`` through the real loop and summarise it."""
    return summarise(run_experiment(step_spec(name, gains, **kw)))


def loop_margins(
    name: str,
    gains: dict[str, Any],
    *,
    delay_s: float = DEFAULT_TRANSPORT_DELAY_S,
    truth_modes: int = 5,
) -> dict[str, Any]:
    """Margins of the sampled loop as the rig runs it: the controller designed on the 3-mode
    model for ``delay_s`` (as the loop builds it), closed around a ``truth_modes`` plant.

    The delay margin is read at ``delay_s``; when the loop is unstable there it is read at
    zero delay instead (the largest delay the design survives, which is then below ``delay_s``).
    """
    truth = FlexLinkModel(n_modes=truth_modes)
    ctrl = make_controller(
        name, model=FlexLinkModel(n_modes=3), dt=1.0 / RATE_HZ, delay_s=delay_s, **gains
    )
    at_rig = margins(truth, ctrl, RATE_HZ, delay_s)
    margin = at_rig.delay_margin_s
    if not at_rig.stable and delay_s > 0:
        margin = margins(truth, ctrl, RATE_HZ, 0.0).delay_margin_s
    return {
        "delay_s": delay_s,
        "spectral_radius": at_rig.spectral_radius,
        "stable": at_rig.stable,
        "delay_margin_s": None if math.isinf(margin) else margin,
        "gain_margin": None if math.isinf(at_rig.gain_margin) else at_rig.gain_margin,
    }


def api_call(url: str, method: str, path: str, body: Any = None) -> tuple[int, Any]:
    """One request to a running FlexLink server: (status code, JSON answer)."""
    import httpx  # only the API questions need it

    r = httpx.request(method, url.rstrip("/") + path, json=body, timeout=120.0)
    return r.status_code, r.json()


def change_rig(url: str, who: str, **changes: Any) -> dict[str, Any]:
    """``PUT /api/model`` on a running server (the lease is taken as ``who`` and given back;
    release it in the console first). Returns the model before and after, and the live
    controller with its margins on the changed rig (``GET /api/controller``)."""
    from server.client import LabClient

    with LabClient(url) as lab:
        before = lab.model().model_dump()
        lab.acquire_lease(who)
        try:
            after = lab.set_model(**changes).model_dump()
        finally:
            lab.release_lease()
        controller = lab.controller().model_dump()
    return {"before": before, "after": after, "controller": controller}


def show(report: Any) -> None:
    """Print a report as the labs' scripts do (JSON, numbers rounded for reading)."""
    json.dump(report, sys.stdout, indent=2, default=str)
    sys.stdout.write("\n")
