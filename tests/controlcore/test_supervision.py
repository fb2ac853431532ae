"""The supervisor against loops made unstable on purpose, and healthy loops it must leave alone.

Virtual time on the sim rig (5-mode plant, 4096-count encoder, 5 mV rms gauge noise) with the
transport delay of the rig's actuator; no network. The unstable loop is the paper's strain
feedback fed the Tustin rate ("filtered", kp 3, kv 1.2, g 1) on a rig with 1 ms delay: it
limit-cycles at the torque limit (issue 12: 4.2 N·m rms, ~54 % of samples saturated).
"""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from controlcore.loop import ControlLoop
from controlcore.safety import Mode, SafetyLimits
from controlcore.simrig import ActuatorOptions, SimRig

PAPER_FILTERED = {"kp": 3.0, "kv": 1.2, "g": 1.0, "estimate": "filtered"}
STEP = {"kind": "step", "amplitude": 1.57}
#: Every torque watchdog off: the twin run shows what the loop does when nothing stops it.
WATCHDOGS_OFF = SafetyLimits(
    oscillation_saturated_fraction=1.0,
    chatter_rms_nm=math.inf,
    thermal_time_constant_s=math.inf,
    divergence_error_floor_rad=math.inf,
    divergence_torque_floor_nm=math.inf,
)


def _run(controller, gains, reference, delay_s, duration_s, limits=None):
    rig = SimRig(clock="virtual", actuator=ActuatorOptions(delay_s=delay_s), gauge_noise_v=0.005)
    loop = ControlLoop(rig, virtual_time=True, ring_seconds=duration_s + 1.0, limits=limits)
    loop.set_controller(controller, gains)
    loop.set_reference(reference)
    loop.run(duration_s=duration_s)
    loop.run_for(duration_s + 0.05)
    rows, _ = loop.ring.read_since(0)
    return loop.status(), {name: rows[:, k] for k, name in enumerate(loop.schema.names)}


def _window_rms(x: np.ndarray, n: int) -> np.ndarray:
    """rms over consecutive windows of n samples."""
    m = x[: x.size // n * n].reshape(-1, n)
    return np.sqrt(np.mean(m * m, axis=1))


@pytest.mark.parametrize(
    ("controller", "gains", "reference"),
    [
        ("strain_feedback", PAPER_FILTERED, STEP),
        ("strain_feedback", PAPER_FILTERED, {"kind": "step", "amplitude": 0.0}),
        ("passivity_pid", {"estimate": "filtered"}, STEP),
    ],
)
def test_a_limit_cycle_faults_within_half_a_second_naming_rms_and_frequency(
    controller, gains, reference
) -> None:
    st, c = _run(controller, gains, reference, 1e-3, 4.0)
    twin_st, twin = _run(controller, gains, reference, 1e-3, 4.0, WATCHDOGS_OFF)
    assert twin_st.reason == "run complete"  # unstopped, it limit-cycles to the end:
    tail = twin["torque"][(twin["t"] >= 2.0) & (twin["mode"] == Mode.RUNNING)]
    assert np.sqrt(np.mean(tail**2)) > 3.5
    # Onset, from the twin alone: the start of the first 100 ms window after which every
    # window has more than 2 N·m rms.
    running = twin["mode"] == Mode.RUNNING
    rms = _window_rms(twin["torque"][running], 100)
    quiet = np.nonzero(rms <= 2.0)[0]
    onset = 0.0 if quiet.size == 0 else 0.1 * (quiet[-1] + 1)
    assert st.mode == "FAULT"
    fault = next(tr for tr in st.transitions if tr["to"] == "FAULT")
    assert fault["t"] <= onset + 0.5
    found = re.match(
        r"(sustained oscillation|torque chatter): .*?([\d.]+) N·m rms.* at (\d+) Hz", st.reason
    )
    assert found, st.reason
    # Both runs are the same (seeded) until the fault, so the twin's torque there is the one
    # the detector saw: it must already be oscillating, not a transient.
    k = int(round(fault["t"] * 1000))
    assert np.sqrt(np.mean(twin["torque"][k - 100 : k] ** 2)) > 1.0
    # The frequency named is the twin's limit cycle, counted by zero crossings over 2 s.
    x = tail - tail.mean()
    crossings = np.count_nonzero(np.signbit(x[1:]) != np.signbit(x[:-1]))
    hz = crossings / 2.0 / (x.size * 1e-3)
    assert float(found.group(3)) == pytest.approx(hz, rel=0.1)
    # Zero torque from the fault on.
    after = c["t"] >= fault["t"] - 1e-9
    assert np.all(c["torque"][after] == 0.0) and np.all(c["mode"][after] == Mode.FAULT)


def test_the_i2t_model_stops_a_limit_cycle_the_detector_was_told_to_ignore() -> None:
    T, tau_c = 2.0, 3.0
    hot = SafetyLimits(
        oscillation_saturated_fraction=1.0,
        chatter_rms_nm=math.inf,
        thermal_continuous_torque_nm=tau_c,
        thermal_time_constant_s=T,
    )
    st, _ = _run("strain_feedback", PAPER_FILTERED, STEP, 1e-3, 6.0, hot)
    _, twin = _run("strain_feedback", PAPER_FILTERED, STEP, 1e-3, 6.0, WATCHDOGS_OFF)
    assert st.mode == "FAULT" and st.reason.startswith("motor I²t thermal limit")
    fault_t = next(tr["t"] for tr in st.transitions if tr["to"] == "FAULT")
    # Closed form with the twin's mean square torque (the limit cycle starts at once, and
    # T ≫ its period): (τ²/τ_c²)(1 − e^(−t/T)) = 1 → t = T·ln(1 / (1 − τ_c²/τ²)).
    mean_sq = float(np.mean(twin["torque"][(twin["t"] < 3.0)] ** 2))
    assert mean_sq > tau_c**2
    expected = T * math.log(1.0 / (1.0 - tau_c**2 / mean_sq))
    assert fault_t == pytest.approx(expected, rel=0.1)


@pytest.mark.parametrize(
    ("controller", "gains", "reference", "delay_s"),
    [
        ("joint_pd", {}, STEP, 0.0),
        ("joint_pd", {}, STEP, 1e-3),
        ("lqr", {}, STEP, 2e-3),
        ("lqr", {}, {"kind": "sine", "amplitude": 0.5, "frequency_hz": 1.0}, 1e-3),
        ("joint_pd", {}, {"kind": "square", "amplitude": 1.0, "frequency_hz": 0.5}, 1e-3),
        ("strain_feedback", {}, STEP, 1e-3),
        ("strain_feedback", PAPER_FILTERED, STEP, 0.0),  # the paper's loop, delay-free
        ("passivity_pid", {}, STEP, 2e-3),
    ],
)
def test_healthy_loops_run_to_completion(controller, gains, reference, delay_s) -> None:
    st, c = _run(controller, gains, reference, delay_s, 4.0)
    assert st.mode == "IDLE" and st.reason == "run complete", st.reason
    assert np.count_nonzero(c["mode"] == Mode.RUNNING) == 4000
