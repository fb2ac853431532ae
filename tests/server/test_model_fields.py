"""The simulated rig's sensor chain and motor through the API (issue 12 item 1).

Every SimRigConfig parameter a lab changes has a ModelUpdate field, so ``PUT /api/model`` and
``POST /api/simulate`` can set it. Expected values are the request's own numbers or the
quantisation a counter of N counts per revolution must show (2π/N), not the server's output.
"""

from __future__ import annotations

import math

import httpx
import numpy as np
from server_harness import LiveServer

_CHAIN = {
    "encoder_counts_per_rev": 1024,
    "adc_bits": 12,
    "gauge_filter_hz": 250.0,
    "torque_constant_nm_per_a": 0.3,
    "current_bandwidth_hz": 800.0,
}


def test_put_model_sets_the_sensor_chain_and_motor(live: LiveServer, operator: httpx.Client):
    before = operator.get("/api/model").json()
    r = operator.put("/api/model", json=_CHAIN)
    assert r.status_code == 200, r.text
    try:
        shown = operator.get("/api/model").json()
        assert shown["params"]["encoder_counts_per_rev"] == 1024
        assert shown["params"]["adc_bits"] == 12
        assert shown["gauge_filter_hz"] == 250.0
        # Setting one motor field switches the motor model on; the other fields keep defaults.
        assert shown["motor"]["torque_constant_nm_per_a"] == 0.3
        assert shown["motor"]["current_bandwidth_hz"] == 800.0
        # Untouched fields keep their values.
        assert shown["actuator"]["delay_s"] == before["actuator"]["delay_s"]
    finally:
        restore = {
            "encoder_counts_per_rev": before["params"]["encoder_counts_per_rev"],
            "adc_bits": before["params"]["adc_bits"],
            "gauge_filter_hz": before["gauge_filter_hz"] or 0,  # 0 switches the filter off
            "motor": before["motor"] is not None,
        }
        assert operator.put("/api/model", json=restore).status_code == 200
    after = operator.get("/api/model").json()
    assert after["motor"] == before["motor"]
    assert after["gauge_filter_hz"] == before["gauge_filter_hz"]


def test_simulate_with_a_coarse_encoder_shows_its_quantisation(live: LiveServer):
    """A 256-count encoder: every hub-angle reading is a whole multiple of 2π/256."""
    body = {
        "controller": {"name": "strain_feedback", "gains": {}},
        "reference": {"kind": "step", "amplitude": 0.5},
        "duration_s": 0.5,
        "model": {"encoder_counts_per_rev": 256},
        "fields": ["t", "hub_angle"],
    }
    r = httpx.post(live.url + "/api/simulate", json=body, timeout=120.0)
    assert r.status_code == 200, r.text
    theta = np.asarray(r.json()["signals"]["hub_angle"], dtype=float)
    counts = theta / (2.0 * math.pi / 256)
    # 1e-9 counts: float rounding of k·2π/256 only; a 4096-count reading would miss by ≥ 1/16.
    np.testing.assert_allclose(counts, np.round(counts), atol=1e-9)
    assert np.ptp(counts) >= 10  # it moved: the check is not on a hub at rest


def test_bad_chain_values_are_refused_naming_the_field(operator: httpx.Client):
    for body, field in (
        ({"adc_bits": 0}, "adc_bits"),
        ({"encoder_counts_per_rev": 2.5}, "encoder_counts_per_rev"),
        ({"voltage_limit_v": -1}, "voltage_limit_v"),
        ({"gauge_filter_hz": math.inf}, "gauge_filter_hz"),
    ):
        content = str(body).replace("'", '"').replace("inf", "Infinity")
        r = operator.put(
            "/api/model", content=content, headers={"Content-Type": "application/json"}
        )
        assert r.status_code == 422, (body, r.text)
        assert field in (r.json().get("field") or ""), (body, r.json())


def test_state_reports_the_real_time_factor(http: httpx.Client) -> None:
    """The lockstep sim rig advances one period per cycle: simulated seconds per wall second
    can only be below 1 (a slow machine) and never above it by more than timing jitter."""
    clock = http.get("/api/state").json()["clock"]
    rtf = clock["realtime_factor"]
    assert rtf is not None and 0.0 < rtf <= 1.05, clock
