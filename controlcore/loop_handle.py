"""What a caller holds to drive a control loop, whichever runner it is in.

``LoopHandle`` is the protocol both runners implement: ``ControlLoop`` (a thread of this
process, or virtual time) and ``LoopProcess`` (a child process). ``LoopStatus`` is its one
status record; its keys are the same whether the loop is alive or dead, so a caller never has
to guess what a dead loop looks like (``alive=False``, mode "FAULT", a reason naming the death).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol

from .backend import Backend
from .ring import SampleRing
from .signals import SampleSchema

__all__ = ["LoopHandle", "LoopStatus"]


@dataclass
class LoopStatus:
    """A loop's state at one instant. SI units; ``timing`` values in seconds (``*_s``).

    alive: the loop runs cycles (False: its thread or process is gone).
    mode / reason: the supervisor's mode name (IDLE, RUNNING, FAULT, ESTOP) and why.
    controller: {"name", "gains"}; reference: the reference spec as applied.
    timing: rate_hz, cycles, overruns, period_error_{p50,p99,max}_s, exec_time_{...}_s.
    transitions: the supervisor's recent transitions [{"t", "from", "to", "reason"}].
    run: {"id", "start_seq", "end_seq", "duration_s"} of the latest run.
    backend: the backend's capabilities and lifecycle state; backend_error its last failure.
    limits: the SafetyLimits in force. t: loop time [s]. virtual_time: runs via run_for.
    realtime_factor: loop seconds per wall second over the last second (1.0 keeps up).
    realtime: {"cpu": pinned CPU or None, "note": why not pinned}.
    thermal_load: the motor's I²t thermal state, 1.0 = trip level.
    stalled: alive, but no cycle for a while (``cycle_age_s`` [s] since the newest began):
    the process is stopped or starved; the other fields are as last known.
    """

    alive: bool
    mode: str
    reason: str
    controller: dict[str, Any] = field(default_factory=dict)
    reference: dict[str, Any] = field(default_factory=dict)
    timing: dict[str, float] = field(default_factory=dict)
    transitions: list[dict[str, Any]] = field(default_factory=list)
    run: dict[str, Any] = field(default_factory=dict)
    backend: dict[str, Any] = field(default_factory=dict)
    backend_error: str = ""
    limits: dict[str, Any] = field(default_factory=dict)
    t: float = 0.0
    virtual_time: bool = False
    realtime_factor: float = 0.0
    realtime: dict[str, Any] = field(default_factory=dict)
    thermal_load: float = 0.0
    stalled: bool = False
    cycle_age_s: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    # Mapping-style reads, so callers written against the old status dict keep working while
    # they move to attributes (remove once server/ and bench/ use attributes).
    def __getitem__(self, key: str) -> Any:
        if key not in self.__dataclass_fields__:
            raise KeyError(key)
        return getattr(self, key)

    def get(self, key: str, default: Any = None) -> Any:
        return getattr(self, key) if key in self.__dataclass_fields__ else default

    def keys(self) -> Iterator[str]:
        return iter(self.__dataclass_fields__)

    def __contains__(self, key: object) -> bool:
        return key in self.__dataclass_fields__


class LoopHandle(Protocol):
    """The commands and views of a running control loop (``ControlLoop`` or ``LoopProcess``).

    Commands raise ``controlcore.loop.LoopCommandError`` (code "conflict", "invalid" naming the
    field, or "not_found"); each returns a small dict describing what it did.
    """

    @property
    def schema(self) -> SampleSchema: ...

    @property
    def ring(self) -> SampleRing: ...

    @property
    def alive(self) -> bool: ...

    def wait_until_ended(self, timeout_s: float) -> bool:
        """Block up to ``timeout_s``; True once the loop has ended (its thread died, or its
        process), so a watcher learns of a death the moment it happens, without polling."""
        ...

    def set_controller(self, name: str, gains: dict[str, Any] | None = None) -> dict[str, Any]: ...

    def set_gains(self, gains: dict[str, Any]) -> dict[str, Any]: ...

    def set_reference(self, spec: dict[str, Any]) -> dict[str, Any]: ...

    def run(self, duration_s: float | None = None) -> dict[str, Any]: ...

    def stop(self) -> dict[str, Any]: ...

    def estop(self) -> dict[str, Any]: ...

    def reset(self, rig: bool = False) -> dict[str, Any]: ...

    def home(
        self, *, torque_limit_nm: float = 1.0, timeout_s: float | None = None, wait: bool = True
    ) -> dict[str, Any]:
        """Slow, torque-limited joint move to θ = 0; blocks (``wait``) until IDLE "homed" or
        FAULT ("homing timed out", or a limit that stayed on). Returns mode, reason, homing
        {from_rad, duration_s, timeout_s, torque_limit_nm, seq}, hub_angle_rad, hub_rate_rad_s."""
        ...

    def replace_backend(self, factory: Callable[[], Backend]) -> dict[str, Any]: ...

    def status(self) -> LoopStatus: ...

    def quick_status(self) -> LoopStatus:
        """Never waits (no lock, no command): for health checks."""
        ...

    def shutdown(self) -> None: ...
