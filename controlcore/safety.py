"""The safety supervisor: the last word on every torque that reaches the amplifier.

States (as on a real rig):

    IDLE --run--> RUNNING --stop/complete--> IDLE
      any --fault--> FAULT(reason) --reset--> IDLE
      any --estop--> ESTOP (latched)  --reset--> IDLE

Each cycle ``check`` turns the controller's wish into the allowed torque: zero unless RUNNING;
a non-finite or unusable measurement, a non-finite torque, or a hub-angle / tip-deflection
limit crossed → FAULT with zero torque *in the same cycle*; otherwise saturation at the rig's
torque limit. Loop overruns are counted; too many in a row, or too many within one second,
→ FAULT. Every transition is recorded with its time and reason.
"""

from __future__ import annotations

import collections
import enum
import math
from dataclasses import asdict, dataclass

from .signals import Measurement

__all__ = ["Mode", "SafetyLimits", "Supervisor", "Transition"]


class Mode(enum.IntEnum):
    IDLE = 0
    RUNNING = 1
    FAULT = 2
    ESTOP = 3


@dataclass(frozen=True)
class SafetyLimits:
    """Limits the supervisor enforces. SI units."""

    torque_limit_nm: float = 5.0  # [N m] saturation (the amplifier's limit)
    hub_angle_limit_rad: float = 2.0 * math.pi  # [rad] |θ| beyond this → FAULT
    tip_deflection_limit_m: float = 0.3  # [m] |ŵ(L)| beyond this → FAULT
    max_consecutive_overruns: int = 20  # overrun cycles in a row → FAULT
    max_overruns_per_second: int = 100  # overruns within 1 s → FAULT
    stale_periods: float = 2.0  # a reading older than this many periods → FAULT

    def __post_init__(self) -> None:
        for name in ("torque_limit_nm", "hub_angle_limit_rad", "tip_deflection_limit_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v}")
        if self.max_consecutive_overruns < 1 or self.max_overruns_per_second < 1:
            raise ValueError("overrun thresholds must be >= 1")
        if not self.stale_periods >= 1:
            raise ValueError("stale_periods must be >= 1")

    def to_dict(self) -> dict:
        return asdict(self)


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

    def __init__(self, limits: SafetyLimits | None = None, history: int = 500) -> None:
        self.limits = limits or SafetyLimits()
        self.mode = Mode.IDLE
        self.reason = "ready"
        self.transitions: collections.deque[Transition] = collections.deque(maxlen=history)
        self.transition_count = 0  # every transition ever (the deque keeps the last ones)
        self._consecutive_overruns = 0
        self._overrun_times: collections.deque[float] = collections.deque()
        self.overruns = 0

    # --- transitions ---------------------------------------------------------------------
    def _go(self, t: float, target: Mode, reason: str) -> None:
        if target is self.mode and reason == self.reason:
            return
        self.transitions.append(Transition(t, self.mode, target, reason))
        self.transition_count += 1
        self.mode = target
        self.reason = reason

    def start(self, t: float) -> None:
        """IDLE → RUNNING. Raises RuntimeError from FAULT/ESTOP (reset first)."""
        if self.mode in (Mode.FAULT, Mode.ESTOP):
            raise RuntimeError(f"cannot run in {self.mode.name} ({self.reason}); reset first")
        self._consecutive_overruns = 0
        self._overrun_times.clear()
        self._go(t, Mode.RUNNING, "run")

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
        if abs(m.hub_angle) > lim.hub_angle_limit_rad:
            self.fault(t, f"hub angle {m.hub_angle:.3f} rad beyond ±{lim.hub_angle_limit_rad} rad")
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
        cap = lim.torque_limit_nm
        return cap if torque > cap else (-cap if torque < -cap else torque)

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
                self.fault(t, f"{len(times)} loop overruns within 1 s")

    def status(self) -> dict:
        return {
            "mode": self.mode.name,
            "reason": self.reason,
            "transitions": [tr.to_dict() for tr in self.transitions],
        }
