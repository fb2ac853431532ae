"""The safety supervisor's state machine and per-cycle checks."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal as sp_signal

from controlcore.divergence import DivergenceDetector
from controlcore.experiment import run_experiment
from controlcore.loop import ControlLoop
from controlcore.references import REFERENCE_KINDS
from controlcore.safety import Mode, OscillationDetector, SafetyLimits, Supervisor, ThermalModel
from controlcore.signals import Measurement, RefSample
from controlcore.simrig import SimRigConfig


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


# --- slow divergence (issue 24) -------------------------------------------------------------
def _divergence(**kw) -> DivergenceDetector:
    lim = SafetyLimits(**kw)
    return DivergenceDetector(
        1e-3,
        error_floor_rad=lim.divergence_error_floor_rad,
        reference_factor=lim.divergence_reference_factor,
        reference_window_s=lim.divergence_reference_window_s,
        torque_floor_nm=lim.divergence_torque_floor_nm,
        rate_per_s=lim.divergence_rate_per_s,
    )


@pytest.mark.parametrize("hz", [0.1, 0.9, 5.0, 20.0])
def test_a_growing_swing_after_a_step_trips_at_any_frequency(hz: float) -> None:
    """A 0.2 rad step, then an error swinging at ``hz`` and growing e-fold in 1 s from 0.02 rad.
    Unmistakable: the swing reaches 3 x the step (no loop with a sensitivity peak under 3
    does that). It must trip before then (at the latest within a swing's quarter period of
    crossing the 2 x step + 0.1 rad bound, which comes first), and not before the swing
    exceeds the 0.2 rad the step itself explains."""
    dt, step = 1e-3, 0.2
    t = np.arange(int(40.0 / dt)) * dt
    # the step's own error decays in 0.3 s; the growing swing rides on it
    err = step * np.exp(-t / 0.1) + 0.02 * np.exp(t) * np.sin(2 * np.pi * hz * t)
    det = _divergence()
    trip = next((k for k in range(t.size) if det.update(err[k], 0.0, step)), None)
    assert trip is not None
    unmistakable = int(np.argmax(np.abs(err) > 3 * step))
    assert 0 < unmistakable and trip <= unmistakable
    assert np.max(np.abs(err[:trip])) > step  # past what the step explains, never a hair trigger
    assert abs(err[trip]) > 2 * step + 0.1  # the bound: 2 x peak-to-peak + 0.1 rad


@pytest.mark.parametrize("ref_kind", ["sine", "square", "chirp"])
def test_a_loop_that_tracks_a_moving_reference_is_not_divergence(ref_kind: str) -> None:
    """Tracking errors a stable loop makes: lag up to 1.5 x the amplitude on a sine or chirp
    (a sensitivity peak of 1.5), a square wave's whole jump at each edge. 60 s, no trip."""
    dt, amp = 1e-3, 0.5
    t = np.arange(int(60.0 / dt)) * dt
    if ref_kind == "sine":
        ref = amp * np.sin(2 * np.pi * 0.5 * t)
        err = 1.5 * amp * np.sin(2 * np.pi * 0.5 * t - 1.0)
    elif ref_kind == "square":
        ref = amp * np.sign(np.sin(2 * np.pi * 0.2 * t))
        since_edge = t % 2.5
        err = 2 * amp * np.exp(-since_edge / 0.3) * np.sign(np.sin(2 * np.pi * 0.2 * t))
    else:
        f = 0.1 + (10.0 - 0.1) * t / 60.0
        phase = 2 * np.pi * np.cumsum(f) * dt
        ref = amp * np.sin(phase)
        err = amp * np.minimum(1.5, f / 2.0) * np.sin(phase - 1.0)
    det = _divergence()
    assert not any(det.update(err[k], 0.0, ref[k]) for k in range(t.size))


def test_growing_torque_above_30_hz_trips_within_a_second_of_being_unmistakable() -> None:
    """Joint PD's 2 ms divergence in miniature: 90 Hz torque growing e-fold in 1.3 s (0.77/s)
    on 0.01 N·m rms of noise. Unmistakable: 0.2 N·m rms above 30 Hz and growing (ten times the
    default laws' 0.016-0.02 N·m, docs/physics.md). It must trip within 1 s of that; a steady
    0.5 N·m at 90 Hz (below the chatter limit, not growing) and a square wave's kicks must not."""
    dt = 1e-3
    t = np.arange(int(12.0 / dt)) * dt
    rng = np.random.default_rng(3)
    noise = rng.normal(0.0, 0.01, t.size)
    amp = 0.002 * np.exp(0.77 * t)
    grow = noise + amp * np.sin(2 * np.pi * 90.0 * t)
    det = _divergence()
    reasons = (det.update(0.0, grow[k], 0.0) for k in range(t.size))
    trip, reason = next(((k, why) for k, why in enumerate(reasons) if why), (None, ""))
    unmistakable = int(np.argmax(amp / math.sqrt(2) > 0.2))  # rms of the 90 Hz part
    assert trip is not None and reason.startswith("slow divergence: torque above 30 Hz growing")
    assert unmistakable - 500 < trip <= unmistakable + 1000
    steady = noise + 0.5 * math.sqrt(2) * np.sin(2 * np.pi * 90.0 * t)
    det = _divergence()
    assert not any(det.update(0.0, steady[k], 0.0) for k in range(t.size))
    kicks = noise + 2.0 * (np.abs(np.diff(np.sign(np.sin(2 * np.pi * 0.2 * t)), prepend=0)) > 0)
    det = _divergence()
    assert not any(det.update(0.0, kicks[k], 0.0) for k in range(t.size))


def _loop_run(controller: dict, reference: dict, duration_s: float, delay_s: float, **limits):
    """A virtual-time ControlLoop run on the sim rig with 5 mV gauge noise (the shipped limits
    unless ``limits`` switch a detector off): (t, hub angle, reference, torque, reason)."""
    rig = (
        SimRigConfig()
        .updated({"delay_s": delay_s, "gauge_noise_v": 0.005})
        .build(1000.0, "virtual")
    )
    loop = ControlLoop(
        rig, rate_hz=1000.0, virtual_time=True, ring_seconds=duration_s + 1.0,
        limits=SafetyLimits(**limits), controller=controller, reference=reference,
    )  # fmt: skip
    try:
        loop.run(duration_s)
        loop.run_for(duration_s + 2e-3)
        run = loop.run_info()
        end = run["end_seq"] if run["end_seq"] is not None else loop.ring.seq
        rows, _ = loop.ring.read_since(run["start_seq"], max_rows=end - run["start_seq"])
        idx, status = loop.schema.index, loop.status()
    finally:
        loop.shutdown()
    cols = [rows[:, idx[c]] for c in ("t", "hub_angle", "reference", "torque")]
    return (*cols, status.reason)


def _hp_block_rms(torque: np.ndarray, dt: float = 1e-3, block: int = 100) -> np.ndarray:
    """rms per 0.1 s block of the torque through a 30 Hz 2nd-order Butterworth high-pass
    (scipy's design: independent of the supervisor's own filter)."""
    sos = sp_signal.butter(2, 30.0, btype="highpass", fs=1.0 / dt, output="sos")
    hp = sp_signal.sosfilt(sos, torque)
    n = hp.size // block
    return np.sqrt(np.mean(hp[: n * block].reshape(n, block) ** 2, axis=1))


OFF = {"divergence_error_floor_rad": math.inf, "divergence_torque_floor_nm": math.inf}


def test_the_passivity_pid_with_ki_30_is_stopped_for_slow_divergence() -> None:
    """Issue 24: ki = 30 (allowed up to 1000) swings the hub at 0.9 Hz, growing, until the tip
    limit stops it. With the detector off the run shows when the swing becomes unmistakable
    (the hub 3 x the 0.2 rad step away from the reference); with it on it faults "slow
    divergence" before then."""
    ctrl, ref = {"name": "passivity_pid", "gains": {"ki": 30.0}}, {"kind": "step", "amplitude": 0.2}
    t, hub, r, _, reason = _loop_run(ctrl, ref, 10.0, 1e-3, **OFF)
    assert "slow divergence" not in reason and t[-1] < 9.0  # another limit stopped it, later
    unmistakable = t[int(np.argmax(np.abs(r - hub) > 0.6))]
    t_on, hub_on, r_on, _, reason_on = _loop_run(ctrl, ref, 10.0, 1e-3)
    assert reason_on.startswith("slow divergence: tracking error")
    assert t_on[-1] <= unmistakable
    assert np.max(np.abs(r_on - hub_on)) > 0.2  # it was growing past the step, not a hair trigger


def test_joint_pd_at_2_ms_is_stopped_for_slow_divergence() -> None:
    """Issue 24: joint PD's rate feedback drives mode 4 (90 Hz) through a 2 ms delay; it grew
    7 s until the chatter check. Measured with the detector off (scipy's own high-pass): the
    step leaves ≈ 0.2 N·m rms above 30 Hz that first decays, then grows. Unmistakable: the
    rms twice its lowest value after the step (the motion has doubled). It must fault within
    1 s of that, and not while the step's ringing is still decaying."""
    ctrl, ref = {"name": "joint_pd"}, {"kind": "step", "amplitude": 1.57}
    t, _, _, tau, reason = _loop_run(ctrl, ref, 10.0, 2e-3, **OFF)
    assert "chatter" in reason
    rms = _hp_block_rms(tau)
    low = int(np.argmin(rms))
    unmistakable = 0.1 * (low + int(np.argmax(rms[low:] > 2 * rms[low])) + 1)
    assert 3.0 < unmistakable < 7.0  # growth, long before the chatter check's 1 N·m
    t_on, _, _, _, reason_on = _loop_run(ctrl, ref, 10.0, 2e-3)
    assert reason_on.startswith("slow divergence: torque above 30 Hz growing")
    assert 0.1 * low < t_on[-1] <= unmistakable + 1.0


GOOD_REFERENCES = {
    "step": {"kind": "step", "amplitude": 1.57},
    "ramp": {"kind": "ramp", "amplitude": 1.57, "duration": 1.0},
    "trapezoid": {"kind": "trapezoid", "amplitude": 1.57},
    "sine": {"kind": "sine", "amplitude": 0.2617, "frequency_hz": 0.318},
    "square": {"kind": "square", "amplitude": 0.5, "frequency_hz": 0.2},
    "chirp": {"kind": "chirp", "amplitude": 0.02, "f0_hz": 0.1, "f1_hz": 10.0, "duration": 20.0},
    "minimum_jerk": {"kind": "minimum_jerk", "amplitude": 1.57, "duration": 1.0},
    "sampled": {"kind": "sampled", "times": [0, 1, 2, 4, 6], "values": [0, 0.5, -0.5, 1.0, 0]},
}


@pytest.mark.parametrize("name", ["strain_feedback", "passivity_pid", "lqr"])
def test_no_false_divergence_trip_on_the_good_loops_over_every_reference_kind(name: str) -> None:
    """The default observer-fed laws at the rig's 1 ms, 5 mV gauge noise, 60 s of every
    reference kind: every run completes (a FAULT of any kind fails it). The chirp is 0.02 rad:
    at 10 Hz a 0.1 rad chirp really bends the LQR's tip to the 0.3 m limit (6.5 m/rad there,
    measured), which is a true fault, not a false one."""
    assert set(GOOD_REFERENCES) == set(REFERENCE_KINDS)
    for kind, ref in GOOD_REFERENCES.items():
        spec = {
            "controller": {"name": name},
            "reference": ref,
            "duration_s": 60.0,
            "rig": {"gauge_noise_v": 0.005},
        }
        result = run_experiment(spec)
        assert result.meta["mode"] == "IDLE", (kind, result.meta["reason"])
        assert result.meta["reason"] == "run complete", kind


def test_the_supervisor_checks_divergence_only_for_a_law_that_tracks_the_reference() -> None:
    """The hub runs 0.5 rad off a still 0 rad reference it started on: a tracking law has
    diverged (bound 0.1 rad), an open-loop torque profile (which ignores the reference) has
    not."""
    for tracking, expect in ((True, Mode.FAULT), (False, Mode.RUNNING)):
        sup = Supervisor()
        sup.start(0.0)
        for k in range(50):
            sup.check(k * 1e-3, _meas(hub_angle=0.0 if k < 10 else 0.5), 1.0)
            sup.observe(k * 1e-3, 1.0, 1.0, RefSample(0.0), tracking=tracking)
        assert sup.mode is expect
        if tracking:
            assert sup.reason.startswith("slow divergence: tracking error 0.500 rad")
