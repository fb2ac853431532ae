"""The simulated rig's actuator model: backlash, Coulomb friction, delay, clocks, seeding."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from hw.sim import ActuatorOptions, SimRig

# A simple joint PD on the encoder (motor-side) angle with inertia feed-forward, tracking
# 0.5 rad at 0.5 Hz: slow against the first flexible mode (~2.6 Hz), so without backlash the
# hub follows to a few mrad (encoder quantum 1.5 mrad).
KP, KD, RATE_CUTOFF = 10.0, 0.2, 60.0  # [N m/rad], [N m s/rad], [rad/s]
AMPLITUDE, FREQ = 0.5, 0.5  # [rad], [Hz]


def sine_tracking_error(backlash_rad: float, seconds: float = 7.0) -> np.ndarray:
    """|true hub angle − reference| [rad] over the last two periods of a PD sine track."""
    rig = SimRig(clock="virtual", actuator=ActuatorOptions(backlash_rad=backlash_rad))
    rig.configure()
    rig.activate()
    dt = rig.dt
    inertia = rig.params.total_inertia
    w = 2 * math.pi * FREQ
    alpha = math.exp(-dt * RATE_CUTOFF)
    prev, rate = None, 0.0
    errors = []
    for k in range(int(seconds / dt)):
        t = k * dt
        r, rd, rdd = (
            AMPLITUDE * math.sin(w * t),
            AMPLITUDE * w * math.cos(w * t),
            -AMPLITUDE * w * w * math.sin(w * t),
        )
        theta = rig.read().hub_angle  # what the encoder on the motor shaft says
        if prev is not None:
            rate = alpha * rate + (1 - alpha) * (theta - prev) / dt
        prev = theta
        rig.write(inertia * rdd + KP * (r - theta) + KD * (rd - rate))
        rig.advance(dt)
        if t >= seconds - 2 / FREQ:
            errors.append(rig.true_state[0] - r)
    return np.abs(errors)


@pytest.mark.parametrize("backlash_rad", [0.01, 0.02, 0.03])
def test_backlash_adds_half_its_width_to_the_sine_tracking_error(backlash_rad: float) -> None:
    """The model: the encoder sits on the motor, the hub b/2 behind it on the loaded side, so
    a PD that tracks with the encoder leaves the hub off by ≈ b/2 (b = 0.03 rad gives the
    paper's 0.015 rad). Measured median/(b/2): 1.11, 1.04, 1.12; the band allows the PD's own
    few-mrad error and the chatter at torque reversals."""
    err = np.median(sine_tracking_error(backlash_rad))
    assert 0.85 * backlash_rad / 2 <= err <= 1.35 * backlash_rad / 2


def test_without_backlash_the_tracking_error_vanishes() -> None:
    """Off: the same PD tracks to 3.1 mrad median (2 encoder counts), a fifth of the
    paper's 0.015 rad, and the error grows monotonically once backlash is on."""
    off = np.median(sine_tracking_error(0.0))
    assert off < 0.3 * 0.015
    errs = [np.median(sine_tracking_error(b)) for b in (0.01, 0.03)]
    assert off < errs[0] < errs[1]


def test_backlash_encoder_reads_the_motor_side_of_the_gap() -> None:
    """Under a steady positive torque the encoder leads the hub by b/2."""
    b = 0.02
    rig = SimRig(clock="virtual", actuator=ActuatorOptions(backlash_rad=b))
    rig.configure()
    rig.activate()
    rig.write(-0.05)
    rig.advance(0.05)
    rig.write(0.05)  # reversal: the rotor crosses the gap, then pushes the hub
    rig.advance(0.2)
    assert rig.motor_angle() - rig.true_state[0] == pytest.approx(b / 2)
    reading = rig.read()
    assert reading.hub_angle == pytest.approx(rig.motor_angle(), abs=rig.encoder.resolution)


def test_torque_gap_at_a_reversal_lasts_the_crossing_time() -> None:
    b, jm, tau = 0.02, 1e-5, 0.1
    rig = SimRig(clock="virtual", actuator=ActuatorOptions(backlash_rad=b, rotor_inertia=jm))
    rig.configure()
    rig.activate()
    rig.write(-tau)
    rig.advance(0.01)
    rig.write(tau)
    gap_steps = 0
    for _ in range(50):
        rig.advance(rig.dt)
        if rig.applied_torque == 0.0:
            gap_steps += 1
    expected = math.sqrt(2 * b * jm / tau) / rig.dt  # 2 ms at 1 kHz
    assert abs(gap_steps - expected) <= 1


def test_coulomb_friction_stops_a_coasting_hub() -> None:
    def coast(friction_nm: float) -> float:
        rig = SimRig(clock="virtual", actuator=ActuatorOptions(coulomb_friction_nm=friction_nm))
        rig.configure()
        rig.activate()
        rig.write(0.5)
        rig.advance(0.2)
        rig.write(0.0)
        rig.advance(1.5)  # 0.1 N m stops ~1.4 rad/s on 0.075 kg m^2 within ~1.1 s
        start = float(rig.true_state[0])
        rig.advance(0.5)
        return abs(float(rig.true_state[0]) - start)  # hub travel while coasting [rad]

    free, braked = coast(0.0), coast(0.1)
    assert free > 0.5  # only viscous b_R = 0.01 N m s/rad: it keeps turning
    assert braked < 0.02 * free  # stopped (the beam's residual ringing moves it a little)


def test_transport_delay_shifts_the_response_by_the_delay() -> None:
    def first_motion(delay_s: float) -> float:
        rig = SimRig(clock="virtual", actuator=ActuatorOptions(delay_s=delay_s))
        rig.configure()
        rig.activate()
        for k in range(200):
            rig.write(1.0)
            rig.advance(rig.dt)
            if rig.applied_torque != 0.0:
                return k * rig.dt
        raise AssertionError("torque never arrived")

    assert first_motion(0.0) == 0.0
    assert first_motion(0.02) == pytest.approx(0.02, abs=1e-9)


def test_same_seed_same_readings_and_noise_differs_by_seed() -> None:
    def trace(seed: int) -> np.ndarray:
        rig = SimRig(clock="virtual", gauge_noise_v=0.01, seed=seed)
        rig.configure()
        rig.activate()
        out = []
        for _ in range(100):
            rig.write(0.3)
            rig.advance(rig.dt)
            out.append(rig.read().gauge_volts)
        return np.array(out)

    np.testing.assert_array_equal(trace(3), trace(3))
    assert not np.array_equal(trace(3), trace(4))


def test_virtual_clock_moves_only_when_advanced_and_realtime_follows_the_wall() -> None:
    rig = SimRig(clock="virtual")
    rig.configure()
    t0 = rig.read().t
    assert rig.read().t == t0
    rig.advance(0.01)
    assert rig.now() == pytest.approx(t0 + 0.01)
    rt = SimRig(clock="realtime")
    rt.configure()
    first = rt.read().t
    time.sleep(0.05)
    elapsed = rt.read().t - first
    assert 0.04 <= elapsed <= 0.5  # caught up with the wall clock, in whole periods


def test_retime_keeps_the_physical_state() -> None:
    rig = SimRig(clock="virtual")
    rig.configure()
    rig.activate()
    rig.write(0.5)
    rig.advance(0.1)
    before = rig.true_state
    rig.retime(0.002)
    assert rig.dt == 0.002
    np.testing.assert_array_equal(rig.true_state, before)
    rig.advance(0.002)
    assert rig.now() == pytest.approx(0.102)
    with pytest.raises(ValueError):
        rig.retime(0.0)


@pytest.mark.parametrize(
    "bad",
    [
        {"backlash_rad": -0.1},
        {"backlash_rad": 1.0},
        {"delay_s": 0.5},
        {"coulomb_friction_nm": math.nan},
        {"coulomb_velocity_rad_s": 0.0},
    ],
)
def test_actuator_options_refuse_unphysical_values(bad: dict) -> None:
    with pytest.raises(ValueError):
        ActuatorOptions(**bad)
