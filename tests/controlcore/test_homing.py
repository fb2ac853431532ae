"""Homing (issue 12 item 6): the loop's slow, torque-limited move back to θ = 0 at rest.

Virtual time on the default sim rig (5 modes, 1 ms transport delay, 4096-count encoder) with
5 mV rms gauge noise. Expected values from the minimum-jerk reference's own algebra: with
s(u) = 10u³ − 15u⁴ + 6u⁵ the peak of ds/du is 30·(1/2)²·(1/2)² = 1.875 at u = 1/2, so a move of
|θ₀| at a peak rate of 1.5 rad/s lasts T = 1.875 |θ₀| / 1.5 and its reference rate peaks at
1.5 rad/s. The end condition is |θ| < 2 mrad with the arm at rest for 0.5 s.
"""

from __future__ import annotations

import functools
import math
from pathlib import Path

import numpy as np
import pytest

from controlcore.loop import ControlLoop, LoopCommandError
from controlcore.loop_process import LoopProcess
from controlcore.safety import Mode, SafetyLimits
from controlcore.simrig import SimRigConfig

RIG = SimRigConfig(gauge_noise_v=0.005)
LIMITS = SafetyLimits(max_stall_s=math.inf)  # virtual time: no wall-clock stalls to judge


def _loop(theta0: float, limits: SafetyLimits = LIMITS) -> ControlLoop:
    rig = RIG.build(1000.0, clock="virtual", initial_angle=theta0)
    loop = ControlLoop(rig, virtual_time=True, ring_seconds=30.0, limits=limits)
    loop.run_for(0.01)  # the estimator has read the start angle
    return loop


def _home(loop: ControlLoop, max_s: float = 20.0) -> dict:
    info = loop.home()
    assert info["mode"] == "RUNNING" and info["reason"] == "homing"
    waited = 0.0
    while loop.mode is Mode.RUNNING and waited < max_s:
        loop.run_for(0.25)
        waited += 0.25
    return info["homing"]


def _columns(loop: ControlLoop, since: int = 0) -> dict[str, np.ndarray]:
    rows, _ = loop.ring.read_since(since)
    return {name: rows[:, k] for k, name in enumerate(loop.schema.names)}


def test_homing_from_1_57_rad_ends_at_rest_at_zero_within_the_torque_cap() -> None:
    loop = _loop(1.57)
    user = (loop.status().controller, loop.status().reference)
    move = _home(loop)
    st = loop.status()
    assert (st.mode, st.reason) == ("IDLE", "homed")
    # The encoder floors: 1.57 rad reads as count 1023 of 4096, 1.5693 rad.
    assert move["from_rad"] == pytest.approx(1.57, abs=2 * math.pi / 4096)
    assert move["duration_s"] == pytest.approx(1.875 * move["from_rad"] / 1.5, rel=1e-9)
    assert move["torque_limit_nm"] == 1.0
    c = _columns(loop, move["seq"])
    homing = c["mode"] == Mode.RUNNING
    assert np.max(np.abs(c["torque"][homing])) <= 1.0 + 1e-12
    assert np.max(np.abs(c["reference_rate"][homing])) == pytest.approx(1.5, rel=1e-3)
    t_end = c["t"][homing][-1] - c["t"][homing][0]
    assert move["duration_s"] + 0.5 <= t_end < move["duration_s"] + 10.0
    # At rest at 0: measured within 2 mrad, the true hub within a count more.
    assert abs(loop.estimator.measurement.hub_angle) < 2e-3
    assert abs(loop.backend.true_state[0]) < 2e-3 + 2 * math.pi / 4096
    # The user's controller and reference were not touched.
    assert (st.controller, st.reference) == user
    reasons = [tr["reason"] for tr in st.transitions]
    assert reasons[-2:] == ["homing", "homed"]


def test_homing_works_beyond_the_hub_angle_limit_and_the_limit_comes_back() -> None:
    loop = _loop(7.0)  # beyond ±2π: every run faults on its first cycle
    loop.run()
    loop.run_for(0.01)
    assert loop.mode is Mode.FAULT and "hub angle 7.000 rad" in loop.status().reason
    with pytest.raises(LoopCommandError, match="reset first"):
        loop.home()
    loop.reset()
    move = _home(loop)
    assert move["from_rad"] == pytest.approx(7.0, abs=2e-3)
    st = loop.status()
    assert (st.mode, st.reason) == ("IDLE", "homed")
    assert abs(loop.estimator.measurement.hub_angle) < 2e-3
    # The relaxed limit was for that move only: a normal run has ±2π again.
    assert loop.supervisor.hub_angle_limit_rad == pytest.approx(7.5, abs=2e-3)
    loop.run(duration_s=0.05)
    loop.run_for(0.1)
    assert loop.supervisor.hub_angle_limit_rad == LIMITS.hub_angle_limit_rad
    assert loop.status().reason == "run complete"


def test_homing_times_out_into_fault_and_keeps_the_tip_limit() -> None:
    loop = _loop(1.57)
    loop.home(timeout_s=1.0)  # shorter than the 1.96 s reference
    loop.run_for(1.2)
    st = loop.status()
    assert (st.mode, st.reason) == ("FAULT", "homing timed out")
    assert st.transitions[-1]["t"] == pytest.approx(0.01 + 1.0, abs=3e-3)
    # The tip-deflection limit stays on during the move.
    loop = _loop(1.57, SafetyLimits(max_stall_s=math.inf, tip_deflection_limit_m=1e-3))
    loop.home()
    loop.run_for(1.0)
    assert loop.mode is Mode.FAULT and loop.status().reason.startswith("tip deflection")


def test_homing_is_refused_while_running_and_with_a_bad_torque_limit() -> None:
    loop = _loop(0.0)
    loop.run()
    with pytest.raises(LoopCommandError, match="already running"):
        loop.home()
    loop.stop()
    with pytest.raises(LoopCommandError) as err:
        loop.home(torque_limit_nm=-1.0)
    assert err.value.field == "torque_limit_nm"


def test_reset_rig_puts_the_simulated_rig_at_rest_at_zero() -> None:
    loop = _loop(7.0)
    old = loop.backend
    assert loop.reset(rig=True)["rig_reset"] is True
    assert loop.backend is not old
    assert np.all(loop.backend.true_state == 0.0)
    loop.run_for(0.01)
    assert loop.estimator.measurement.hub_angle == 0.0
    assert loop.mode is Mode.IDLE


def _segments() -> set[str]:
    return {p.name for p in Path("/dev/shm").iterdir()}


def test_a_killed_loop_process_leaves_no_shared_memory_behind() -> None:
    before = _segments()
    loop = LoopProcess(
        functools.partial(SimRigConfig().build, 1000.0, "realtime"), limits=LIMITS, spin_s=0.0
    )
    try:
        names = {loop.ring.shm_name.lstrip("/"), loop._stats.ring.shm_name.lstrip("/")}
        assert names <= _segments() - before
        loop.kill("killed by the test")
        assert loop.status().alive is False
        assert not names & _segments()  # unlinked by the parent once found dead
        loop.reset()  # respawn: new segments
        fresh = {loop.ring.shm_name.lstrip("/"), loop._stats.ring.shm_name.lstrip("/")}
        assert fresh <= _segments() and not fresh & names
    finally:
        loop.shutdown()
    assert not (names | fresh) & _segments()
