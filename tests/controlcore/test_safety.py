"""The safety supervisor's state machine and per-cycle checks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controlcore.safety import Mode, SafetyLimits, Supervisor
from controlcore.signals import Measurement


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
