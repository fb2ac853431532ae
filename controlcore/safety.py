"""The safety supervisor: the last word on every torque that reaches the amplifier.

States (as on a real rig):

    IDLE --run--> RUNNING --stop/complete--> IDLE
      any --fault--> FAULT(reason) --reset--> IDLE
      any --estop--> ESTOP (latched)  --reset--> IDLE

Each cycle ``check`` turns the controller's wish into the allowed torque: zero unless RUNNING;
a non-finite or unusable measurement, a non-finite torque, or a hub-angle / tip-deflection
limit crossed → FAULT with zero torque *in the same cycle*; otherwise saturation at the rig's
torque limit. Loop overruns are counted; too many in a row, or too many within one second,
→ FAULT, and so does any single stall longer than ``max_stall_s`` (a stopped process, a
blocking read). Two watchdogs on the torque itself:

- ``OscillationDetector``: a sustained limit cycle (torque saturated in much of a window while
  reversing sign at tens of Hz) or chatter (torque above ``chatter_band_hz`` with more than
  ``chatter_rms_nm`` rms while the reference is still) → FAULT naming the rms and the
  dominant frequency, within one window (0.2 s by default) of it being established.
- ``DivergenceDetector`` (``controlcore.divergence``): slow growth at any frequency from
  0.1 Hz up, the tracking error against what the reference explains and the torque above
  30 Hz growing exponentially → FAULT "slow divergence".
- ``ThermalModel``: the motor's I²t winding heating, a first-order model driven by
  (τ/τ_continuous)²; its load reaching 1 → FAULT.

Every transition is recorded with its time and reason.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np

from .divergence import DivergenceDetector
from .signals import Measurement, Mode, RefSample

__all__ = [
    "Mode",
    "OscillationDetector",
    "SafetyLimits",
    "Supervisor",
    "ThermalModel",
    "Transition",
]


@dataclass(frozen=True)
class SafetyLimits:
    """Limits the supervisor enforces. SI units."""

    torque_limit_nm: float = 5.0  # [N m] saturation (the amplifier's limit)
    hub_angle_limit_rad: float = 2.0 * math.pi  # [rad] |θ| beyond this → FAULT
    tip_deflection_limit_m: float = 0.3  # [m] |ŵ(L)| beyond this → FAULT
    max_consecutive_overruns: int = 20  # overrun cycles in a row → FAULT
    max_overruns_per_second: int = 100  # overruns within 1 s → FAULT
    # [s] no fresh reading for longer than this → FAULT "stale measurement"; shorter gaps
    # (a late or lost frame) are ridden through on each reading's own timestamp. 20 ms: above
    # the gaps measured on the emulator link (8.8 ms; a 16 ms late board tick once), 0.4x the
    # board's 50 ms watchdog (hw/PROTOCOL.md section 7).
    max_stale_s: float = 0.02
    max_stall_s: float = 5e-3  # [s] one cycle this late (real time) → FAULT; inf: off
    oscillation_window_s: float = 0.2  # [s] window of the oscillation/chatter detector
    oscillation_saturated_fraction: float = 0.3  # saturated share of the window → suspect
    oscillation_min_hz: float = 15.0  # [Hz] ...and reversing at least this often → FAULT
    chatter_band_hz: float = 30.0  # [Hz] high-pass corner of the chatter detector
    chatter_rms_nm: float = 1.0  # [N m] band-limited rms, reference still → FAULT; inf: off
    thermal_continuous_torque_nm: float = 3.0  # [N m] torque the motor holds indefinitely
    thermal_time_constant_s: float = 20.0  # [s] winding heating time constant; inf: off
    # Slow divergence (controlcore.divergence): tracking error beyond factor x the
    # reference's peak-to-peak over the window + floor, or torque above 30 Hz growing faster
    # than the rate [1/s] past its floor. inf floors switch a channel off.
    divergence_error_floor_rad: float = 0.1  # [rad] 65 encoder counts
    divergence_reference_factor: float = 2.0  # [-] a sensitivity peak of 2 (6 dB)
    divergence_reference_window_s: float = 10.0  # [s] one period at 0.1 Hz
    divergence_torque_floor_nm: float = 0.2  # [N m] rms above 30 Hz
    divergence_rate_per_s: float = 0.5  # [1/s] e-folding in 2 s or faster

    def __post_init__(self) -> None:
        for name in (
            "torque_limit_nm",
            "hub_angle_limit_rad",
            "tip_deflection_limit_m",
            "oscillation_window_s",
            "oscillation_min_hz",
            "chatter_band_hz",
            "thermal_continuous_torque_nm",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v}")
        for name in (
            "max_stall_s",
            "chatter_rms_nm",
            "thermal_time_constant_s",
            "divergence_error_floor_rad",
            "divergence_reference_factor",
            "divergence_reference_window_s",
            "divergence_torque_floor_nm",
            "divergence_rate_per_s",
        ):
            v = getattr(self, name)
            if math.isnan(v) or v <= 0:
                raise ValueError(f"{name} must be > 0 (inf switches it off), got {v}")
        if not 0 < self.oscillation_saturated_fraction <= 1:
            raise ValueError("oscillation_saturated_fraction must be in (0, 1]")
        if self.max_consecutive_overruns < 1 or self.max_overruns_per_second < 1:
            raise ValueError("overrun thresholds must be >= 1")
        if not (math.isfinite(self.max_stale_s) and self.max_stale_s > 0):
            raise ValueError(f"max_stale_s must be finite and > 0, got {self.max_stale_s}")

    def to_dict(self) -> dict:
        # JSON has no inf: a switched-off limit reads as null.
        return {k: (None if v == math.inf else v) for k, v in asdict(self).items()}


class OscillationDetector:
    """Sustained oscillation and chatter in the torque, over a sliding window. Real-time safe.

    Fed every RUNNING cycle with the torque the controller asked for and the one applied.
    Two findings, each returned as a reason string (else ""):

    - limit cycle: the request is saturated in more than ``oscillation_saturated_fraction``
      of the window and the applied torque reversed sign at least 2·f_min·window times
      (a healthy large step saturates with one sign, then reverses once or twice);
    - chatter: the applied torque through a 2nd-order Butterworth high-pass at
      ``chatter_band_hz`` has an rms above ``chatter_rms_nm`` in each half of the window
      (sustained: one abrupt reversal puts its energy in a few ms), while the reference has
      not moved for the whole window.

    The dominant frequency in the reason comes from an FFT of the window, computed only when
    tripping.
    """

    def __init__(self, limits: SafetyLimits, dt: float) -> None:
        self.dt = float(dt)
        self.n = max(16, int(round(limits.oscillation_window_s / self.dt)))
        self.cap = limits.torque_limit_nm
        self.sat_limit = limits.oscillation_saturated_fraction * self.n
        self.min_reversals = 2.0 * limits.oscillation_min_hz * self.n * self.dt
        self.half = self.n // 2
        self.chatter_sq_limit = limits.chatter_rms_nm**2 * self.half  # per half window
        self.band_hz = limits.chatter_band_hz
        # Butterworth high-pass by the bilinear transform, pre-warped to the corner.
        nyquist = 0.5 / self.dt
        wc = math.tan(math.pi * min(self.band_hz, 0.45 * 2 * nyquist) * self.dt)
        k = 1.0 / (1.0 + math.sqrt(2.0) * wc + wc * wc)
        self._b = (k, -2.0 * k, k)
        self._a = (2.0 * (wc * wc - 1.0) * k, (1.0 - math.sqrt(2.0) * wc + wc * wc) * k)
        self.reset()

    def reset(self) -> None:
        n = self.n
        self._raw = [0.0] * n  # applied torque [N m]
        self._hp_sq = [0.0] * n  # squared high-passed torque [N² m²]
        self._sat = [0] * n
        self._rev = [0] * n
        self._k = 0  # samples seen since reset
        self._sum_sq = 0.0  # over the window
        self._recent_sq = 0.0  # over its newest half
        self._n_sat = 0
        self._n_rev = 0
        self._x1 = self._x2 = self._y1 = self._y2 = 0.0
        self._sign = 0
        self._still = 0  # cycles the reference has not moved
        self._last_ref = math.nan

    def update(self, wanted: float, applied: float, ref: RefSample) -> str:
        """One cycle; returns a reason to fault, else ""."""
        i = self._k % self.n
        b0, b1, b2 = self._b
        a1, a2 = self._a
        y = b0 * applied + b1 * self._x1 + b2 * self._x2 - a1 * self._y1 - a2 * self._y2
        self._x2, self._x1, self._y2, self._y1 = self._x1, applied, self._y1, y
        sq = y * y
        self._sum_sq += sq - self._hp_sq[i]
        self._recent_sq += sq - self._hp_sq[i - self.half]  # leaves the newest half
        self._hp_sq[i] = sq
        sat = 1 if abs(wanted) >= self.cap else 0
        self._n_sat += sat - self._sat[i]
        self._sat[i] = sat
        # Reversal: the sign flips across a dead band of 5 % of the limit (noise near 0).
        band = 0.05 * self.cap
        sign = 1 if applied > band else (-1 if applied < -band else self._sign)
        rev = 1 if (sign != self._sign and self._sign != 0) else 0
        self._sign = sign
        self._n_rev += rev - self._rev[i]
        self._rev[i] = rev
        self._raw[i] = applied
        self._still = self._still + 1 if (ref.value == self._last_ref and ref.rate == 0) else 0
        self._last_ref = ref.value
        self._k += 1
        if i == self.n - 1:  # no drift in the running sums
            self._sum_sq = math.fsum(self._hp_sq)
            self._recent_sq = math.fsum(self._hp_sq[self.n - self.half :])
        if self._k < self.n:
            return ""
        if self._n_sat > self.sat_limit and self._n_rev >= self.min_reversals:
            rms, hz = self._rms_and_frequency()
            share = 100.0 * self._n_sat / self.n
            return (
                f"sustained oscillation: torque {rms:.2f} N·m rms at {hz:.0f} Hz, saturated "
                f"{share:.0f} % of the last {self.n * self.dt * 1e3:.0f} ms"
            )
        older_sq = self._sum_sq - self._recent_sq
        if self._still >= self.n and min(self._recent_sq, older_sq) > self.chatter_sq_limit:
            _, hz = self._rms_and_frequency()
            band_rms = math.sqrt(self._sum_sq / self.n)
            return (
                f"torque chatter: {band_rms:.2f} N·m rms above {self.band_hz:.0f} Hz at "
                f"{hz:.0f} Hz while the reference is still"
            )
        return ""

    def _rms_and_frequency(self) -> tuple[float, float]:
        """Applied-torque rms [N m] and the dominant frequency [Hz] of the window."""
        i = self._k % self.n
        x = np.array(self._raw[i:] + self._raw[:i])
        rms = float(np.sqrt(np.mean(x * x)))
        spec = np.abs(np.fft.rfft((x - x.mean()) * np.hanning(x.size)))
        spec[0] = 0.0
        k = int(np.argmax(spec))
        if 0 < k < spec.size - 1:  # parabolic interpolation between bins
            a, b, c = spec[k - 1], spec[k], spec[k + 1]
            den = a - 2 * b + c
            k += 0.5 * (a - c) / den if den != 0 else 0.0
        return rms, k / (x.size * self.dt)


class ThermalModel:
    """I²t heating of the motor winding: load' = ((τ/τ_c)² − load)/T, exact per period.

    load 1.0 is the steady state of the continuous torque τ_c (the trip level); from cold, the
    peak torque τ_p trips after T·ln(1/(1 − (τ_c/τ_p)²)) (2.9 s for 5 N·m, τ_c 2.5 N·m,
    T 10 s). The winding cools while idle: a reset does not make a hot motor cold.
    """

    def __init__(self, limits: SafetyLimits, dt: float) -> None:
        self.inv_tc2 = 1.0 / limits.thermal_continuous_torque_nm**2
        self.alpha = -math.expm1(-dt / limits.thermal_time_constant_s)
        self.load = 0.0

    def update(self, torque: float) -> float:
        self.load += self.alpha * (torque * torque * self.inv_tc2 - self.load)
        return self.load


@dataclass(frozen=True)
class Transition:
    t: float  # [s] loop time
    source: Mode
    target: Mode
    reason: str

    def to_dict(self) -> dict:
        return {
            "t": self.t,
            "from": self.source.name,
            "to": self.target.name,
            "reason": self.reason,
        }


class Supervisor:
    """Mode state machine + per-cycle torque check. Used only from the loop's thread."""

    def __init__(
        self, limits: SafetyLimits | None = None, history: int = 500, dt: float = 1e-3
    ) -> None:
        self.limits = limits or SafetyLimits()
        self.oscillation = OscillationDetector(self.limits, dt)
        self.thermal = ThermalModel(self.limits, dt)
        lim = self.limits
        self.divergence = DivergenceDetector(
            dt,
            error_floor_rad=lim.divergence_error_floor_rad,
            reference_factor=lim.divergence_reference_factor,
            reference_window_s=lim.divergence_reference_window_s,
            torque_floor_nm=lim.divergence_torque_floor_nm,
            rate_per_s=lim.divergence_rate_per_s,
        )
        self._hub_angle = 0.0  # [rad] the last checked measurement's, for the divergence check
        self.mode = Mode.IDLE
        self.reason = "ready"
        #: Called once at a stall or overrun FAULT for the likely cause, appended to the
        #: reason (the real-time loop sets ``realtime.contention_note``); None: nothing.
        self.explain_lateness: Callable[[], str] | None = None
        self.transitions: collections.deque[Transition] = collections.deque(maxlen=history)
        self.transition_count = 0  # every transition ever (the deque keeps the last ones)
        self._consecutive_overruns = 0
        self._overrun_times: collections.deque[float] = collections.deque()
        self.overruns = 0
        # The limits of the current RUNNING spell: a homing move relaxes the hub angle and
        # lowers the torque cap; every start() sets them again.
        self.hub_angle_limit_rad = self.limits.hub_angle_limit_rad
        self.torque_limit_nm = self.limits.torque_limit_nm

    # --- transitions ---------------------------------------------------------------------
    def _go(self, t: float, target: Mode, reason: str) -> None:
        if target is self.mode and reason == self.reason:
            return
        self.transitions.append(Transition(t, self.mode, target, reason))
        self.transition_count += 1
        self.mode = target
        self.reason = reason

    def start(
        self,
        t: float,
        reason: str = "run",
        *,
        hub_angle_limit_rad: float | None = None,
        torque_limit_nm: float | None = None,
    ) -> None:
        """IDLE → RUNNING. Raises RuntimeError from FAULT/ESTOP (reset first).

        ``hub_angle_limit_rad`` / ``torque_limit_nm`` [rad, N m] replace the limits for this
        spell only (a homing move); the torque cap never exceeds ``limits.torque_limit_nm``.
        """
        if self.mode in (Mode.FAULT, Mode.ESTOP):
            raise RuntimeError(f"cannot run in {self.mode.name} ({self.reason}); reset first")
        lim = self.limits
        self.hub_angle_limit_rad = hub_angle_limit_rad or lim.hub_angle_limit_rad
        self.torque_limit_nm = min(torque_limit_nm or lim.torque_limit_nm, lim.torque_limit_nm)
        self._consecutive_overruns = 0
        self._overrun_times.clear()
        self.oscillation.reset()
        self.divergence.reset()
        self._go(t, Mode.RUNNING, reason)

    def stop(self, t: float, reason: str = "stop") -> None:
        if self.mode is Mode.RUNNING:
            self._go(t, Mode.IDLE, reason)

    def fault(self, t: float, reason: str) -> None:
        """Any → FAULT (ESTOP stays latched: it outranks a fault)."""
        if self.mode is not Mode.ESTOP:
            self._go(t, Mode.FAULT, reason)

    def estop(self, t: float, reason: str = "emergency stop") -> None:
        self._go(t, Mode.ESTOP, reason)

    def reset(self, t: float) -> None:
        if self.mode in (Mode.FAULT, Mode.ESTOP):
            self._go(t, Mode.IDLE, "reset")

    # --- per cycle -----------------------------------------------------------------------
    def check(self, t: float, m: Measurement, torque: float) -> float:
        """Real-time path: the torque allowed this cycle [N m]."""
        if self.mode is not Mode.RUNNING:
            return 0.0
        lim = self.limits
        if not m.valid:
            self.fault(t, f"unusable measurement (status {int(m.status)})")
            return 0.0
        self._hub_angle = m.hub_angle
        if abs(m.hub_angle) > self.hub_angle_limit_rad:
            self.fault(t, f"hub angle {m.hub_angle:.3f} rad beyond ±{self.hub_angle_limit_rad} rad")
            return 0.0
        if abs(m.tip_deflection) > lim.tip_deflection_limit_m:
            self.fault(
                t,
                f"tip deflection {m.tip_deflection:.3f} m beyond ±{lim.tip_deflection_limit_m} m",
            )
            return 0.0
        if not math.isfinite(torque):
            self.fault(t, "controller returned a non-finite torque")
            return 0.0
        cap = self.torque_limit_nm
        return cap if torque > cap else (-cap if torque < -cap else torque)

    def check_stall(self, t: float, late_s: float) -> None:
        """A cycle ``late_s`` [s] past its deadline (wall clock) while RUNNING → FAULT."""
        if self.mode is Mode.RUNNING and late_s > self.limits.max_stall_s:
            self.fault(t, f"loop stalled {late_s * 1e3:.0f} ms" + self._why_late())

    def _why_late(self) -> str:
        note = self.explain_lateness() if self.explain_lateness is not None else ""
        return f": {note}" if note else ""

    def observe(
        self, t: float, wanted: float, applied: float, ref: RefSample, *, tracking: bool = True
    ) -> None:
        """Real-time path, after ``check``: the torque watchdogs (oscillation, slow divergence
        unless the law ignores the reference: ``tracking`` False, I²t)."""
        load = self.thermal.update(applied)
        if self.mode is not Mode.RUNNING:
            return
        reason = self.oscillation.update(wanted, applied, ref)
        if not reason and tracking:  # the divergence check needs a law that tracks ref
            reason = self.divergence.update(ref.value - self._hub_angle, applied, ref.value)
        if reason:
            self.fault(t, reason)
        elif load >= 1.0:
            self.fault(
                t,
                f"motor I²t thermal limit: load {load:.2f} (rms torque over "
                f"{self.limits.thermal_time_constant_s:g} s above "
                f"{self.limits.thermal_continuous_torque_nm:g} N·m)",
            )

    def record_cycle(self, t: float, overran: bool) -> None:
        """Count overruns; past a threshold while RUNNING → FAULT."""
        if not overran:
            self._consecutive_overruns = 0
            return
        self.overruns += 1
        self._consecutive_overruns += 1
        times = self._overrun_times
        times.append(t)
        while times and times[0] < t - 1.0:
            times.popleft()
        if self.mode is Mode.RUNNING:
            lim = self.limits
            if self._consecutive_overruns >= lim.max_consecutive_overruns:
                self.fault(t, f"{self._consecutive_overruns} consecutive loop overruns")
            elif len(times) >= lim.max_overruns_per_second:
                self.fault(t, f"{len(times)} loop overruns within 1 s" + self._why_late())
