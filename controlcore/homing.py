"""Homing: bring the hub back to θ = 0 at rest with a slow, torque-limited joint move.

The loop runs ``HomingMove`` instead of the user's controller (which, with its reference, is
left as it was). The move is a joint PD with velocity and acceleration feedforward on a
minimum-jerk reference from the measured angle at the start to 0,

    s(u) = 10u³ − 15u⁴ + 6u⁵,  u = t/T,   r(t) = θ₀ (1 − s(u)),

whose peak rate is 1.875 |θ₀| / T: the duration T comes from the distance and a peak rate
(``rate_rad_s``). After the reference has arrived an integral term (clamped, acting only on
errors beyond the angle tolerance) removes what dry friction would leave. The move is done
once, over the last ``hold_s``, |θ| < ``angle_tol_rad`` throughout and the mean rate
|θ(t) − θ(t − hold_s)| / hold_s < ``rate_tol_rad_s``; it has failed at ``timeout_s``. The mean
rate, not the instantaneous estimate: one encoder count (1.5 mrad) differentiated at 1 kHz is a
0.3 rad/s spike, so an arm at rest on a count edge never shows |θ̇| < 0.01 rad/s.
The damping term uses the estimate as it is: a low-pass on it (tried at 40 rad/s) lags at the
first flexible mode and makes the loop unstable. Every number of the cycle is a float
attribute: ``begin`` and ``update`` allocate nothing beyond the one ``RefSample`` made here.

The PD gains are designed on the rig's rigid-body inertia J (hub + beam + payload about the
axis): k_p = J ω², k_d = 2 ζ J ω with ω = ``bandwidth_rad_s`` = 3 rad/s, ζ = 0.7 (k_p 0.68
N·m/rad, k_d 0.32 N·m·s/rad on the paper rig). Low on purpose: with the rig's 1 ms transport
delay and ζ = 0.001 on modes 3-5, joint PD with k_d ≥ 0.6 is unstable on the sampled loop
(controlcore.margins: spectral radius 1.00001 at k_p 1.5, k_d 0.6), while k_p 0.75, k_d 0.3
has a 2.4 ms delay margin and a gain margin of 2.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from .model import FlexLinkModel
from .ring import SampleRing
from .signals import Measurement, RefSample, SampleSchema

__all__ = ["HomingMove", "HomingOptions", "describe", "rigid_inertia", "wait_for_end"]

DONE, ACTIVE, TIMED_OUT = "homed", "homing", "homing timed out"


@dataclass(frozen=True)
class HomingOptions:
    """How the arm is brought home. SI units."""

    torque_limit_nm: float = 1.0  # [N m] cap on the homing torque (below the amplifier's)
    timeout_s: float | None = None  # [s] whole move; None: the reference's duration + 10 s
    rate_rad_s: float = 1.5  # [rad/s] peak rate of the minimum-jerk reference
    min_duration_s: float = 0.5  # [s] shortest reference
    bandwidth_rad_s: float = 3.0  # [rad/s] closed-loop natural frequency of the PD
    damping_ratio: float = 0.7  # of the rigid-body PD loop
    angle_tol_rad: float = 2e-3  # [rad] |θ| below this ...
    rate_tol_rad_s: float = 0.01  # [rad/s] ... and |θ̇| below this ...
    hold_s: float = 0.5  # [s] ... for this long: homed
    integral_limit_nm: float = 0.3  # [N m] cap of the integral (dry friction) term
    angle_margin_rad: float = 0.5  # [rad] relaxed hub-angle limit: |θ₀| + this

    def __post_init__(self) -> None:
        for name in (
            "torque_limit_nm",
            "rate_rad_s",
            "min_duration_s",
            "bandwidth_rad_s",
            "damping_ratio",
            "angle_tol_rad",
            "rate_tol_rad_s",
            "hold_s",
            "angle_margin_rad",
        ):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        if self.timeout_s is not None and not (
            math.isfinite(self.timeout_s) and self.timeout_s > 0
        ):
            raise ValueError(f"timeout_s must be a finite number > 0, got {self.timeout_s!r}")
        if not (math.isfinite(self.integral_limit_nm) and self.integral_limit_nm >= 0):
            raise ValueError("integral_limit_nm must be finite and >= 0")

    def duration_s(self, distance_rad: float) -> float:
        """Minimum-jerk duration [s] for ``distance_rad``: peak rate 1.875 d / T = rate_rad_s."""
        return max(self.min_duration_s, 1.875 * abs(distance_rad) / self.rate_rad_s)


def rigid_inertia(model: FlexLinkModel) -> float:
    """The rig's rigid-body inertia about the hub axis [kg m²]: hub + beam + payload."""
    p = model.params
    mass_per_length = p.density * p.beam_width * p.beam_thickness  # [kg/m]
    r, length = p.hub_radius, p.beam_length
    beam = mass_per_length * ((r + length) ** 3 - r**3) / 3.0
    payload = p.payload_mass * (r + length) ** 2 + p.payload_inertia
    return p.hub_inertia + beam + payload


class HomingMove:
    """The homing law, run by the loop in place of the user's controller (loop thread)."""

    def __init__(self, model: FlexLinkModel, dt: float, options: HomingOptions) -> None:
        self.options = options
        self.dt = float(dt)
        inertia = rigid_inertia(model)
        w = options.bandwidth_rad_s
        self.inertia = inertia
        self.kp = inertia * w * w  # [N m/rad]
        self.kd = 2.0 * options.damping_ratio * inertia * w  # [N m s/rad]
        self.ki = self.kp * w / 4.0  # [N m/(rad s)], slow beside the PD
        self.window = np.zeros(max(1, int(round(options.hold_s / self.dt))))  # θ history
        self.n_window = 0
        self.ref = RefSample()
        self.theta0 = 0.0
        self.duration = options.min_duration_s
        self.timeout = options.min_duration_s
        self.angle_limit = options.angle_margin_rad
        self.t0 = 0.0
        self.integral = 0.0
        self.state = ACTIVE

    def begin(self, t: float, theta0: float) -> None:
        """Start from the measured angle ``theta0`` [rad] at reading time ``t`` [s].

        The move's clock is the readings' timestamps (``Measurement.t``), not the loop's
        deadlines: a simulated rig in lockstep advances one period per cycle however late the
        cycle, so on a loaded machine the reference and the timeout keep pace with the plant.
        """
        o = self.options
        self.t0, self.theta0 = float(t), float(theta0)
        self.duration = o.duration_s(theta0)
        self.timeout = o.timeout_s if o.timeout_s is not None else self.duration + 10.0
        self.angle_limit = abs(theta0) + o.angle_margin_rad
        self.integral = 0.0
        self.n_window = 0
        self.state = ACTIVE

    def _reference(self, t_run: float) -> RefSample:
        ref, big_t = self.ref, self.duration
        u = t_run / big_t
        if u >= 1.0:
            ref.value = ref.rate = ref.accel = 0.0
            return ref
        u2 = u * u
        s = u2 * u * (10.0 - 15.0 * u + 6.0 * u2)
        ds = 30.0 * u2 * (1.0 - u) * (1.0 - u)
        dds = 60.0 * u - 180.0 * u2 + 120.0 * u2 * u
        ref.value = self.theta0 * (1.0 - s)
        ref.rate = -self.theta0 * ds / big_t
        ref.accel = -self.theta0 * dds / (big_t * big_t)
        return ref

    def update(self, m: Measurement) -> float:
        """The homing torque [N m] for this reading (capped); sets ``state``."""
        o = self.options
        t_run = m.t - self.t0
        ref = self._reference(t_run)
        theta = m.hub_angle
        err = ref.value - theta
        if t_run >= self.duration:
            # Only once the reference has arrived: the integral then trims a lasting error.
            if abs(err) > o.angle_tol_rad:
                lim = o.integral_limit_nm
                self.integral = min(lim, max(-lim, self.integral + self.ki * err * self.dt))
            if self._at_rest(theta):
                self.state = DONE
                return 0.0
        if t_run >= self.timeout:
            self.state = TIMED_OUT
            return 0.0
        tau = (
            self.kp * err
            + self.kd * (ref.rate - m.hub_rate)
            + self.inertia * ref.accel
            + self.integral
        )
        cap = o.torque_limit_nm
        return cap if tau > cap else (-cap if tau < -cap else tau)

    def _at_rest(self, theta: float) -> bool:
        """|θ| within tolerance for the whole window and the window's mean rate small."""
        o, window = self.options, self.window
        if abs(theta) >= o.angle_tol_rad:
            self.n_window = 0
            return False
        n, size = self.n_window, window.shape[0]
        oldest = window[n % size]  # θ one window ago (once the window is full)
        window[n % size] = theta
        self.n_window = n + 1
        if n < size:
            return False
        return abs(theta - oldest) < o.rate_tol_rad_s * o.hold_s


def wait_for_end(
    ring: SampleRing, schema: SampleSchema, after_seq: int, timeout_s: float, running: int
) -> np.ndarray | None:
    """Wait until a row published after ``after_seq`` leaves mode ``running``; that row.

    Polls the ring's newest row every 5 ms (the ring is lock-free shared memory; a homing move
    lasts seconds). ``timeout_s`` is the move's own timeout in plant time; the wall-clock bound
    is 3 × that + 5 s (a loaded machine slows a lockstep sim rig). None when it passes first.
    """
    mode_col = schema.index["mode"]
    deadline = time.monotonic() + 3.0 * timeout_s + 5.0
    while True:
        seq = ring.seq
        row = ring.latest()
        if row is not None and seq > after_seq and int(row[mode_col]) != running:
            return row
        if time.monotonic() > deadline:
            return None
        time.sleep(5e-3)


def describe(row: np.ndarray | None, schema: SampleSchema) -> dict[str, Any]:
    """Hub angle and rate [rad, rad/s] of the row the move ended on."""
    if row is None:
        return {}
    ix = schema.index
    return {
        "hub_angle_rad": float(row[ix["hub_angle"]]),
        "hub_rate_rad_s": float(row[ix["hub_rate"]]),
    }
