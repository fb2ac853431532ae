"""The reported delay margin, seen in the time domain through the public API (issue 24).

``GET /api/controller`` reports the live loop's margins; ``POST /api/simulate`` with the
controller's ``design_delay_s`` held at the rig's 1 ms and the simulated rig's delay varied
must show them: 10 % inside the reported margin the run completes, 10 % beyond it the loop
grows and the supervisor stops it. Without ``design_delay_s`` the simulate call redesigns the
predictor for whatever delay it is given, which hides the margin (the run completes).
"""

from __future__ import annotations

from typing import Any

import httpx
import numpy as np

from controlcore.controllers import make_controller
from controlcore.margins import margins
from controlcore.model import FlexLinkModel

STEP = {"kind": "step", "amplitude": 0.5}


def _simulate(http: httpx.Client, controller: dict[str, Any], delay_s: float) -> dict[str, Any]:
    r = http.post(
        "/api/simulate",
        json={
            "controller": controller,
            "reference": STEP,
            "duration_s": 5.0,  # the test server's cap
            "model": {"delay_s": delay_s},
            "fields": ["torque"],
        },
        timeout=120.0,
    )
    assert r.status_code == 200, r.text
    return r.json()


def test_the_reported_delay_margin_holds_in_the_time_domain(operator: httpx.Client) -> None:
    r = operator.put("/api/controller", json={"name": "strain_feedback", "gains": {}})
    assert r.status_code == 200, r.text
    got = operator.get("/api/controller").json()
    m = got["margins"]
    assert m["stable"] and m["delay_s"] == 1e-3
    margin = m["delay_margin_s"]
    # The report is the sampled loop's (checked against python-control's lifted model in
    # tests/controlcore/test_margins.py); here it is recomputed from the library to know it
    # is this loop's: the default strain feedback on the 5-mode rig, 5.8 ms.
    ours = margins(
        FlexLinkModel(n_modes=5),
        make_controller("strain_feedback", model=FlexLinkModel(n_modes=3), delay_s=1e-3),
        1000.0,
        1e-3,
    )
    assert margin == ours.delay_margin_s and 5e-3 < margin < 7e-3
    held = {"name": "strain_feedback", "design_delay_s": 1e-3}
    inside = _simulate(operator, held, round(0.9 * margin, 6))
    assert inside["mode"] == "IDLE" and inside["reason"] == "run complete", inside["reason"]
    torque = np.asarray(inside["signals"]["torque"], dtype=float)
    assert np.max(np.abs(torque[-1000:])) < 0.5  # at rest at the end, not growing
    beyond = _simulate(operator, held, round(1.1 * margin, 6))
    assert beyond["mode"] == "FAULT", beyond["reason"]
    assert beyond["reason"].startswith("slow divergence"), beyond["reason"]
    # the same rig delay with the predictor redesigned for it: the margin is not visible
    redesigned = _simulate(operator, {"name": "strain_feedback"}, round(1.1 * margin, 6))
    assert redesigned["mode"] == "IDLE", redesigned["reason"]


def test_design_delay_is_validated_naming_the_field(http: httpx.Client) -> None:
    r = http.post(
        "/api/simulate",
        json={"controller": {"name": "strain_feedback", "design_delay_s": -1e-3},
              "duration_s": 0.1},
    )  # fmt: skip
    assert r.status_code == 422
    body = r.json()
    assert "design_delay_s" in body["field"] and set(body) >= {"code", "message", "field"}


def test_the_live_controller_refuses_a_design_delay(operator: httpx.Client) -> None:
    """The live loop's predictor assumes the rig's delay: PUT says so instead of ignoring it."""
    r = operator.put("/api/controller", json={"name": "strain_feedback", "design_delay_s": 2e-3})
    assert r.status_code == 422, r.text
    assert r.json()["field"] == "design_delay_s"
    assert operator.get("/api/health").json()["status"] == "ok"  # the loop keeps running
