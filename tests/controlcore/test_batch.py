"""The batch engine against single runs: every point against run_experiment, one by one.

The references are the engines the project already trusts: ``run_experiment(engine="fast")``
(delay-free rig) and ``engine="loop"`` (the real ControlLoop with its supervisor on a SimRig
with the shipped 1 ms transport delay). The batch engine shares none of their per-step code:
it folds plant, delay line and estimator into one matrix over N points.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from controlcore.batch import FAULT, IDLE, BatchUnsupported, run_batch
from controlcore.experiment import ExperimentSpec, run_experiment

# 32-bit gauge ADC: the loop engine's gauge quantum (3.6e-12 strain) is far below what the
# laws react to, so all engines see ideal gauges (as in test_experiment.py).
NO_DELAY = {"params": {"adc_bits": 32}, "actuator": {"delay_s": 0.0}}
SHIPPED_DELAY = {"params": {"adc_bits": 32}}  # the default rig: 1 ms transport delay
STEP = {"kind": "step", "amplitude": 1.0}
SIGNALS = ("torque", "hub_angle", "tip_deflection", "true_tip_angle", "true_tip_deflection")

CASES = [
    ("strain_feedback", [{"kp": 3.0, "kv": 1.2}, {"kp": 1.0, "kv": 0.3, "g": 2.0},
                         {"kp": 6.0, "kv": 0.1, "g": 0.5}]),
    ("strain_feedback", [{"estimate": "filtered", "kp": 2.0},
                         {"estimate": "filtered", "kp": 5.0, "kv": 0.5, "g": -0.2},
                         {"estimate": "filtered", "moment_source": "gauge", "gauge_index": 1}]),
    ("joint_pd", [{"kp": 1.5}, {"kp": 4.0, "kd": 0.2}, {"kp": 0.5, "kd": 2.0}]),
    ("lqr", [{}, {"q_theta": 50.0}, {"q_integral": 0.0, "r": 0.3}]),
]  # fmt: skip


def _spec(name: str, rig: dict, duration: float = 3.0) -> ExperimentSpec:
    return ExperimentSpec.model_validate(
        {"controller": {"name": name}, "reference": STEP, "duration_s": duration, "rig": rig}
    )


def _single(spec: ExperimentSpec, gains: dict, engine: str):
    choice = spec.controller.model_copy(update={"gains": {**spec.controller.gains, **gains}})
    return run_experiment(spec.model_copy(update={"controller": choice}), engine=engine)


def _close(got: float, want: float | None, rel: float, abs_: float = 0.0) -> None:
    """``want`` from run_metrics' JSON: None stands for inf/nan (never settled or rose)."""
    if want is None:
        assert not math.isfinite(got), got
    else:
        assert got == pytest.approx(want, rel=rel, abs=abs_)


@pytest.mark.parametrize(("name", "points"), CASES, ids=[f"{c[0]}-{i}" for i, c in
                                                         enumerate(CASES)])  # fmt: skip
def test_every_point_matches_the_fast_engine(name: str, points: list[dict]) -> None:
    """Signals to 1e-9 (absolute, rad / m / N m): both engines compute the same sums in
    another order, ~1e-13 apart over 3000 steps of a stable loop; the encoder angle is
    identical (the same counts). Metrics to 1e-9 relative: the same definitions on signals
    1e-13 apart (settling times are sample instants: equal)."""
    spec = _spec(name, NO_DELAY)
    batch = run_batch(spec, points, record=SIGNALS)
    for i, gains in enumerate(points):
        single = _single(spec, gains, "fast")
        assert len(single) == batch.t.size == 3000
        for sig in SIGNALS:
            diff = np.max(np.abs(batch.signals[sig][:, i] - single[sig]))
            assert diff < 1e-9, (gains, sig, diff)
        np.testing.assert_array_equal(batch.signals["hub_angle"][:, i], single["hub_angle"])
        step = single.metrics["step_true_tip_angle"]
        got = batch.point_metrics(i)
        _close(got["settling_time_s"], step["settling_time"], 1e-12)
        # overshoot is 100·(peak − target)/move: 1e-12 rad on the peak is 1e-10 %
        _close(got["overshoot_pct"], step["overshoot"], 1e-9, 1e-9)
        _close(got["rise_time_s"], step["rise_time"], 1e-9)
        _close(got["final_value_rad"], step["final_value"], 1e-9)
        assert got["peak_tip_deflection_m"] == pytest.approx(
            single.metrics["peak_true_tip_deflection_m"], rel=1e-9
        )
        assert got["peak_torque_nm"] == pytest.approx(single.metrics["peak_torque_nm"], rel=1e-9)
        tau = single["torque"]
        assert got["torque_rms_nm"] == pytest.approx(float(np.sqrt(np.mean(tau**2))), rel=1e-9)
        sat = float(np.mean(np.abs(tau) >= 5.0))
        assert got["saturation_fraction"] == pytest.approx(sat, abs=1e-12)
        assert got["mode"] == "IDLE"
    # the points differ from one another: the comparison compares something
    peaks = batch.metrics["peak_tip_deflection_m"]
    assert np.ptp(peaks) > 0.1 * np.max(peaks)


def test_delay_and_supervisor_match_the_loop_engine() -> None:
    """With the shipped 1 ms delay (which the fast engine refuses) against the real loop and
    supervisor: torques to 1e-8 N·m (the loop's 32-bit gauge ADC and its plant's own rounding
    leave ~2e-9, as in test_experiment.py), the encoder angle identical; a point that trips
    the tip-deflection limit faults at the same cycle with the supervisor's own reason."""
    spec = _spec("joint_pd", SHIPPED_DELAY, duration=2.0)
    points = [{"kp": 1.5}, {"kp": 30.0, "kd": 0.05}]
    batch = run_batch(spec, points, record=("torque", "hub_angle"), supervise=True)
    stable = _single(spec, points[0], "loop")
    assert stable.meta["mode"] == "IDLE"
    assert np.max(np.abs(batch.signals["torque"][:, 0] - stable["torque"])) < 1e-8
    np.testing.assert_array_equal(batch.signals["hub_angle"][:, 0], stable["hub_angle"])
    assert batch.mode[0] == IDLE
    faulted = _single(spec, points[1], "loop")
    assert faulted.meta["mode"] == "FAULT"
    assert batch.mode[1] == FAULT
    assert batch.reason[1] == faulted.meta["reason"]
    t_fault = faulted.transitions[-1]["t"]
    assert batch.fault_time_s[1] == pytest.approx(t_fault, abs=1e-9)
    n = len(faulted)
    np.testing.assert_allclose(batch.signals["torque"][:n, 1], faulted["torque"], atol=1e-8)


def test_observer_law_with_delay_matches_the_loop_engine() -> None:
    """strain_feedback's Kalman observer predicted over the 1 ms delay: the same 1e-8 N·m."""
    spec = _spec("strain_feedback", SHIPPED_DELAY, duration=2.0)
    points = [{"kp": 3.0, "kv": 1.2}, {"kp": 6.0, "kv": 3.0, "g": 2.0}]
    batch = run_batch(spec, points, record=("torque", "true_tip_angle"), supervise=True)
    for i, gains in enumerate(points):
        single = _single(spec, gains, "loop")
        assert single.meta["mode"] == "IDLE" and batch.mode[i] == IDLE
        assert np.max(np.abs(batch.signals["torque"][:, i] - single["torque"])) < 1e-8
        diff = np.max(np.abs(batch.signals["true_tip_angle"][:, i] - single["true_tip_angle"]))
        assert diff < 1e-8


def test_refusals_name_the_field() -> None:
    with pytest.raises(BatchUnsupported) as err:
        run_batch(_spec("passivity_pid", NO_DELAY), [{}])
    assert err.value.field == "controller.name"
    with pytest.raises(BatchUnsupported) as err:
        run_batch(_spec("strain_feedback", NO_DELAY), [{"variant": "paper_integral"}])
    assert err.value.field == "controller.gains.variant"
    noisy = {**NO_DELAY, "gauge_noise_v": 0.005}
    with pytest.raises(BatchUnsupported) as err:
        run_batch(_spec("joint_pd", noisy), [{}])
    assert err.value.field == "rig.gauge_noise_v"
    with pytest.raises(ValueError, match="points"):
        run_batch(_spec("joint_pd", NO_DELAY), [])


def test_progress_reports_fractions_up_to_one() -> None:
    seen: list[float] = []
    run_batch(_spec("joint_pd", NO_DELAY, duration=0.5), [{}, {"kp": 2.0}], progress=seen.append)
    assert seen and seen[-1] == 1.0
    assert all(0 < a < b for a, b in zip(seen, seen[1:], strict=False))
