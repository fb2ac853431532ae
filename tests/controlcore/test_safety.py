"""The safety supervisor's state machine and per-cycle checks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controlcore.safety import Mode, OscillationDetector, SafetyLimits, Supervisor, ThermalModel
from controlcore.signals import Measurement, RefSample


def _meas(**kw) -> Measurement:
    return Measurement(strains=np.zeros(3), modal=np.zeros(3), modal_rate=np.zeros(3), **kw)


def test_zero_torque_unless_running() -> None:
    sup = Supervisor()
    assert sup.check(0.0, _meas(), 3.0) == 0.0
    sup.start(0.0)
    assert sup.check(0.001, _meas(), 3.0) == 3.0


def test_torque_is_saturated_at_the_limit() -> None:
    sup = Supervisor(SafetyLimits(torque_limit_nm=5.0))
    sup.start(0.0)
    for wanted in (-1e9, -5.0001, 5.0001, 1e9):
        assert abs(sup.check(0.0, _meas(), wanted)) == 5.0


@pytest.mark.parametrize(
    ("meas", "torque", "reason"),
    [
        ({"valid": False}, 1.0, "unusable measurement"),
        ({"hub_angle": 7.0}, 1.0, "hub angle"),
        ({"tip_deflection": -0.4}, 1.0, "tip deflection"),
        ({}, math.nan, "non-finite torque"),
        ({}, math.inf, "non-finite torque"),
    ],
)
def test_faults_give_zero_torque_in_the_same_cycle(meas, torque, reason) -> None:
    sup = Supervisor()
    sup.start(0.0)
    assert sup.check(0.5, _meas(**meas), torque) == 0.0
    assert sup.mode is Mode.FAULT
    assert reason in sup.reason
    assert sup.transitions[-1].t == 0.5 and sup.transitions[-1].target is Mode.FAULT
    assert sup.check(0.501, _meas(), 1.0) == 0.0  # stays safe until reset


def test_estop_latches_until_reset_and_outranks_faults() -> None:
    sup = Supervisor()
    sup.start(0.0)
    sup.estop(1.0)
    sup.fault(1.1, "something else")
    assert sup.mode is Mode.ESTOP
    with pytest.raises(RuntimeError, match="reset first"):
        sup.start(1.2)
    sup.stop(1.3)
    assert sup.mode is Mode.ESTOP
    sup.reset(1.4)
    assert sup.mode is Mode.IDLE
    sup.start(1.5)
    assert sup.mode is Mode.RUNNING
    names = [(tr.source.name, tr.target.name, tr.reason) for tr in sup.transitions]
    assert names == [
        ("IDLE", "RUNNING", "run"),
        ("RUNNING", "ESTOP", "emergency stop"),
        ("ESTOP", "IDLE", "reset"),
        ("IDLE", "RUNNING", "run"),
    ]


def test_overruns_past_the_threshold_fault() -> None:
    sup = Supervisor(SafetyLimits(max_consecutive_overruns=5))
    sup.start(0.0)
    for k in range(4):
        sup.record_cycle(k * 1e-3, overran=True)
    sup.record_cycle(0.004, overran=False)  # a good cycle resets the run of overruns
    for k in range(4):
        sup.record_cycle(0.005 + k * 1e-3, overran=True)
    assert sup.mode is Mode.RUNNING
    sup.record_cycle(0.01, overran=True)
    assert sup.mode is Mode.FAULT and "consecutive loop overruns" in sup.reason
    assert sup.overruns == 9


def test_overruns_per_second_fault() -> None:
    sup = Supervisor(SafetyLimits(max_overruns_per_second=10, max_consecutive_overruns=100))
    sup.start(0.0)
    for k in range(9):
        sup.record_cycle(k * 0.05, overran=True)
        sup.record_cycle(k * 0.05 + 0.001, overran=False)
    assert sup.mode is Mode.RUNNING
    sup.record_cycle(0.46, overran=True)
    assert sup.mode is Mode.FAULT and "within 1 s" in sup.reason


def test_limits_are_validated() -> None:
    with pytest.raises(ValueError, match="torque_limit_nm"):
        SafetyLimits(torque_limit_nm=math.nan)
    with pytest.raises(ValueError, match="tip_deflection_limit_m"):
        SafetyLimits(tip_deflection_limit_m=0.0)


def test_a_single_long_stall_faults_only_while_running() -> None:
    sup = Supervisor(SafetyLimits(max_stall_s=5e-3))
    sup.check_stall(0.0, 2.085)
    assert sup.mode is Mode.IDLE  # nothing to stop
    sup.start(0.0)
    sup.check_stall(0.1, 4.9e-3)
    assert sup.mode is Mode.RUNNING
    sup.check_stall(0.2, 2.085)
    assert sup.mode is Mode.FAULT and sup.reason == "loop stalled 2085 ms"
    off = Supervisor(SafetyLimits(max_stall_s=math.inf))
    off.start(0.0)
    off.check_stall(0.0, 1e6)
    assert off.mode is Mode.RUNNING
    assert SafetyLimits(max_stall_s=math.inf).to_dict()["max_stall_s"] is None
    with pytest.raises(ValueError, match="max_stall_s"):
        SafetyLimits(max_stall_s=math.nan)


def _feed(det: OscillationDetector, torques, refs=None, cap: float = 5.0) -> tuple[int, str]:
    """Feed requested torques (applied = saturated); the first index that trips and why."""
    for k, wanted in enumerate(torques):
        applied = max(-cap, min(cap, wanted))
        ref = RefSample(0.0) if refs is None else refs[k]
        reason = det.update(wanted, applied, ref)
        if reason:
            return k, reason
    return -1, ""


def test_a_saturated_limit_cycle_trips_within_one_window_naming_its_frequency() -> None:
    dt = 1e-3
    det = OscillationDetector(SafetyLimits(), dt)
    t = np.arange(2000) * dt
    wanted = 8.0 * np.sin(2 * np.pi * 90.0 * t)  # asks ±8, gets ±5
    k, reason = _feed(det, wanted)
    assert 0 <= k < det.n  # the first full window (200 samples) already trips
    assert reason.startswith("sustained oscillation")
    hz = float(reason.split(" at ")[1].split(" Hz")[0])
    assert hz == pytest.approx(90.0, abs=3.0)  # FFT bin 5 Hz, interpolated
    # The rms and the saturated share of the window that tripped, from the signal itself
    # (|8 sin| > 5 for 1 − 2·asin(5/8)/π = 57 % of the time).
    window = np.clip(wanted[k + 1 - det.n : k + 1], -5.0, 5.0)
    assert f"torque {np.sqrt(np.mean(window**2)):.2f} N·m rms" in reason
    share = 100 * np.mean(np.abs(wanted[k + 1 - det.n : k + 1]) >= 5.0)
    assert f"saturated {share:.0f} %" in reason and 50 < share < 65


def test_a_large_step_saturating_one_way_is_not_an_oscillation() -> None:
    dt = 1e-3
    det = OscillationDetector(SafetyLimits(), dt)
    # 0.3 s at the limit, one reversal, then a decaying brake: a healthy bang-bang move.
    bang = np.concatenate(
        [np.full(300, 9.0), np.full(150, -9.0), -2.0 * np.exp(-np.arange(2000) * 5e-3)]
    )
    refs = [RefSample(1.57)] * bang.size
    assert _feed(det, bang, refs) == (-1, "")


def det_n(dt: float) -> int:
    return OscillationDetector(SafetyLimits(), dt).n


def test_chatter_trips_only_while_the_reference_is_still() -> None:
    dt = 1e-3
    t = np.arange(1000) * dt
    hf = 2.0 * np.sin(2 * np.pi * 100.0 * t)  # 1.41 N·m rms, well above the 30 Hz corner
    k, reason = _feed(OscillationDetector(SafetyLimits(), dt), hf)
    # The first full window of a still reference (plus one: the first sample sets it).
    assert det_n(dt) <= k <= det_n(dt) + 1
    assert reason.startswith("torque chatter: 1.4")  # |H(100 Hz)| = 0.996
    assert "at 100 Hz" in reason
    moving = [RefSample(0.1 * s, 0.1) for s in t]  # a ramp: the torque may work
    assert _feed(OscillationDetector(SafetyLimits(), dt), hf, moving) == (-1, "")
    # 5 Hz, 3 N·m: rigid-body work, attenuated (5/30)² ≈ 0.03 by the high-pass → no trip.
    slow = 3.0 * np.sin(2 * np.pi * 5.0 * t)
    assert _feed(OscillationDetector(SafetyLimits(), dt), slow) == (-1, "")


def test_i2t_trips_at_the_closed_form_time() -> None:
    dt = 1e-3
    lim = SafetyLimits(thermal_continuous_torque_nm=3.0, thermal_time_constant_s=20.0)
    sup = Supervisor(lim, dt=dt)
    sup.start(0.0)
    # From cold at a constant 5 N·m: load(t) = (5/3)²(1 − e^(−t/T)) reaches 1 at
    # t = T·ln(1 / (1 − (3/5)²)) = 20·ln(1.5625) = 8.926 s.
    expected = 20.0 * math.log(1.0 / (1.0 - 0.36))
    k = 0
    while sup.mode is Mode.RUNNING:
        sup.observe(k * dt, 5.0, 5.0, RefSample(float(k)))  # a moving reference: no chatter
        k += 1
    assert k * dt == pytest.approx(expected, abs=2 * dt)
    assert sup.reason.startswith("motor I²t thermal limit")
    # The continuous torque itself never trips (the load tends to 1 from below).
    cool = ThermalModel(lim, dt)
    assert max(cool.update(3.0) for _ in range(200_000)) < 1.0
