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


def _fine_reference(delay_s: float, commands: np.ndarray, dt: float, fine: float) -> np.ndarray:
    """States at every period of the same plant, integrated independently: an exact ZOH on a
    grid of ``fine`` [s] (delay a whole number of fine steps), the delayed torque held per
    fine step. Exact for piecewise-constant torque switching on the fine grid."""
    from scipy.linalg import expm

    rig = SimRig(clock="virtual")
    A, B = rig.model.A, rig.model.B
    n = A.shape[0]
    aug = np.zeros((n + 1, n + 1))
    aug[:n, :n], aug[:n, n:] = A, B
    E = expm(aug * fine)
    phi, gamma = E[:n, :n], E[:n, n]
    per = int(round(dt / fine))
    lag = int(round(delay_s / fine))
    u_fine = np.concatenate([np.zeros(lag), np.repeat(commands, per)])
    x = np.zeros(n)
    out = [x.copy()]
    for j in range(commands.size * per):
        x = phi @ x + gamma * u_fine[j]
        if (j + 1) % per == 0:
            out.append(x.copy())
    return np.array(out)


@pytest.mark.parametrize("delay_s", [0.0004, 0.0015])
def test_fractional_transport_delay_is_exact(delay_s: float) -> None:
    """Issue 12: a delay below (or between) whole periods acts as itself. Against a 10 µs
    exact-ZOH integration of the delayed torque: agreement to 1e-12 of the motion (both are
    exact, only rounding differs), while rounding the delay to whole periods, as before,
    misses by ~1e-2 of it."""
    rng = np.random.default_rng(1)
    commands = rng.uniform(-1.0, 1.0, 40)
    rig = SimRig(clock="virtual", actuator=ActuatorOptions(delay_s=delay_s))
    rig.configure()
    rig.activate()
    states = [rig.true_state]
    for u in commands:
        rig.write(float(u))
        rig.advance(rig.dt)
        states.append(rig.true_state)
    got = np.array(states)
    want = _fine_reference(delay_s, commands, rig.dt, 1e-5)
    scale = np.max(np.abs(want))
    assert np.max(np.abs(got - want)) < 1e-12 * scale + 1e-15
    rounded = _fine_reference(round(delay_s / rig.dt) * rig.dt, commands, rig.dt, 1e-5)
    assert np.max(np.abs(rounded - want)) > 1e-2 * scale
    assert rig.capabilities.transport_delay_s == delay_s


def test_motor_current_loop_lags_and_the_voltage_limit_caps_the_torque() -> None:
    from controlcore.simrig import MotorOptions

    kt, bw = 0.5, 100.0
    rig = SimRig(
        clock="virtual", motor=MotorOptions(torque_constant_nm_per_a=kt, current_bandwidth_hz=bw)
    )
    rig.configure()
    rig.activate()
    rig.write(1.0)
    rig.advance(rig.dt)
    # first period: i(t) = i*(1 − e^{−ωt}), mean torque = τ (1 − (1 − e^{−ω dt})/(ω dt))
    x = 2 * math.pi * bw * rig.dt
    assert rig.applied_torque == pytest.approx(1.0 * (1 - (1 - math.exp(-x)) / x), rel=1e-12)
    weak = SimRig(clock="virtual", motor=MotorOptions(voltage_limit_v=1.0, resistance_ohm=2.0))
    weak.configure()
    weak.activate()
    weak.write(3.0)
    weak.advance(0.02)
    # The current is capped at (V − K_t θ̇)/R: 0.5 A at rest, less as the back-EMF grows.
    # 2 %: the rig evaluates the cap at the period's start speed and the current trails the
    # falling cap by its 1.6 ms time constant (about 1 % here).
    emf = 0.5 * weak.true_state[weak.model.n_modes + 1]
    assert weak.applied_torque == pytest.approx(0.5 * (1.0 - emf) / 2.0, rel=0.02)
    assert weak.applied_torque < 0.25


def test_anti_alias_filter_lags_the_gauges_and_keeps_their_dc_gain() -> None:
    def gauge_trace(filter_hz: float | None) -> np.ndarray:
        rig = SimRig(clock="virtual", gauge_filter_hz=filter_hz, params=None)
        rig.configure()
        rig.activate()
        out = []
        for _ in range(400):
            rig.write(0.2)
            rig.advance(rig.dt)
            out.append(rig.read().strains[0])
        return np.array(out)

    raw, slow = gauge_trace(None), gauge_trace(20.0)
    # 20 Hz first order: the filtered strain lags the raw one during the move
    assert abs(slow[5]) < 0.7 * abs(raw[5])
    # first-order response to the first ~ms of strain: well below it, same sign
    assert np.sign(slow[20]) == np.sign(raw[20])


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


def test_virtual_clock_moves_only_when_advanced() -> None:
    rig = SimRig(clock="virtual")
    rig.configure()
    t0 = rig.read().t
    assert rig.read().t == t0
    rig.advance(0.01)
    assert rig.now() == pytest.approx(t0 + 0.01)


def test_realtime_clock_moves_in_lockstep_and_reports_the_realtime_factor() -> None:
    """Issue 12: each read after the first advances one period, whatever the wall clock did
    (a stall slows simulated time instead of replaying it with the old torque), and the state
    equals a virtual rig fed the same commands."""
    rt, vt = SimRig(clock="realtime"), SimRig(clock="virtual")
    for rig in (rt, vt):
        rig.configure()
        rig.activate()
    assert rt.read().t == vt.read().t == 0.0
    for k, torque in enumerate((0.4, -0.2, 0.7)):
        rt.write(torque)
        vt.write(torque)
        if k == 1:
            time.sleep(0.05)  # a stall of 50 periods between two cycles (not a synchronisation)
        vt.advance(vt.dt)
        assert rt.read().t == pytest.approx((k + 1) * rt.dt, abs=1e-12)
        vt.read()
        np.testing.assert_array_equal(rt.true_state, vt.true_state)
    # 3 periods of plant time over >= 50 ms of wall time
    assert 0.0 < rt.realtime_factor < 3 * rt.dt / 0.05 + 1e-9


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
        {"delay_s": -1e-4},
    ],
)
def test_actuator_options_refuse_unphysical_values(bad: dict) -> None:
    with pytest.raises(ValueError):
        ActuatorOptions(**bad)


def test_sim_rig_config_builds_updates_and_names_the_field() -> None:
    from controlcore.simrig import SimRigConfig, SimRigConfigError

    cfg = SimRigConfig()
    from controlcore.simrig import DEFAULT_TRANSPORT_DELAY_S

    assert cfg.n_modes == 5 and cfg.actuator.delay_s == DEFAULT_TRANSPORT_DELAY_S
    assert ActuatorOptions().delay_s == 0.0  # the keyword-built rig stays ideal
    new = cfg.updated({"payload_mass": 0.1, "delay_s": 0.0015, "encoder_counts_per_rev": 1024})
    assert new.params["payload_mass"] == 0.1 and cfg.params["payload_mass"] == 0.0
    rig = new.build(500.0, "virtual")
    assert rig.dt == 0.002 and rig.encoder.counts_per_rev == 1024
    assert SimRigConfig.from_rig(rig) == new
    assert rig.configure().transport_delay_s == 0.0015
    # JSON round trip: one description in, the same out
    assert SimRigConfig.model_validate(new.model_dump(mode="json")) == new
    for changes, field in (
        ({"payload_mass": -1.0}, "payload_mass"),
        ({"delay_s": 0.5}, "delay_s"),
        ({"warp_drive": 1}, "warp_drive"),
        ({"n_modes": 0}, "n_modes"),
        ({"voltage_limit_v": 0.0}, "voltage_limit_v"),
    ):
        with pytest.raises(SimRigConfigError) as info:
            cfg.updated(changes)
        assert info.value.field == field, (changes, info.value)
    with_motor = cfg.updated({"torque_constant_nm_per_a": 0.3, "gauge_filter_hz": 400.0})
    assert with_motor.motor is not None and with_motor.motor.torque_constant_nm_per_a == 0.3
    assert with_motor.updated({"motor": None}) == with_motor  # None keeps
    off = with_motor.updated({"motor": False, "gauge_filter_hz": 0})
    assert off.motor is None and off.gauge_filter_hz is None


def test_truth_log_grows_past_its_capacity_and_keeps_every_read() -> None:
    rig = SimRig(clock="virtual")
    rig.configure()
    rig.activate()
    rig.record_truth(capacity=2)
    for _ in range(5):
        rig.read()
        rig.write(0.5)
        rig.advance(rig.dt)
    log = rig.truth_log()
    assert log.shape == (5, 2 + rig.model.n_states)
    np.testing.assert_allclose(log[:, 0], np.arange(5) * rig.dt, atol=1e-15)
    assert log[0, 2] == 0.0 < log[-1, 2]  # the hub angle moved under the torque
    assert list(log[1:, 1]) == [0.5] * 4  # applied torque of the period before each read
