"""The backend contract the control loop depends on, shaped after ros2_control's hardware
lifecycle. ``hw`` implements it (sim rig, serial rig); ``controlcore.loop`` only uses it.

    UNCONFIGURED --configure()--> INACTIVE --activate()--> ACTIVE
         ^                           ^  <--deactivate()--    |
         |                           |                        | any failure
         +------- close() ------ ERROR <----------------------+

- configure(): open communication, read capabilities; ``read()`` is allowed from here on.
- activate(): enable the amplifier; ``write()`` is allowed only while ACTIVE.
- deactivate(): write the safe command (zero torque) and disable the amplifier.
- A failure in any call moves the backend to ERROR after writing the safe command where the
  link still allows; ``configure()`` again recovers from ERROR without restarting the process.

``read()`` and ``write()`` are the real-time path: they must not block longer than a period,
must not log, and must not allocate beyond the returned Reading.

``Backend`` is the typed Protocol the loop is written against; ``HardwareBackend`` is the base
class that enforces the lifecycle and implements it.
"""

from __future__ import annotations

import abc
import enum
import math
import time
from dataclasses import dataclass, field
from typing import Protocol

from .params import FlexLinkParams
from .signals import Reading

__all__ = [
    "Backend",
    "BackendState",
    "Capabilities",
    "HardwareBackend",
    "BackendError",
    "BackendStateError",
    "DeviceLostError",
]


class BackendState(enum.Enum):
    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"
    ERROR = "error"


class BackendError(RuntimeError):
    """A backend failed; its state is now ERROR."""


class BackendStateError(BackendError):
    """A call was made in a lifecycle state that does not allow it (e.g. write outside ACTIVE)."""


class DeviceLostError(BackendError):
    """The device stopped answering or vanished (unplugged, port closed)."""


@dataclass(frozen=True)
class Capabilities:
    """What a backend offers; reported by every backend after configure()."""

    name: str  # backend kind, e.g. "sim", "serial"
    n_gauges: int
    gauge_positions_m: tuple[float, ...]  # [m] from the clamp
    encoder_counts_per_rev: int  # [counts/rev]
    torque_limit_nm: float  # [N m] the amplifier's saturation
    rates_hz: tuple[float, ...]  # loop rates supported [Hz]
    realtime: bool  # True when paced by a physical clock (refuses virtual time)
    device: str = ""  # port, serial number or "simulated"
    firmware: str = ""  # firmware/protocol version string
    transport_delay_s: float = 0.0  # [s] known delay from write() to torque at the hub
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.n_gauges != len(self.gauge_positions_m):
            raise ValueError("n_gauges must equal len(gauge_positions_m)")
        if not (math.isfinite(self.torque_limit_nm) and self.torque_limit_nm > 0):
            raise ValueError("torque_limit_nm must be finite and > 0")
        if not self.rates_hz or any(r <= 0 for r in self.rates_hz):
            raise ValueError("rates_hz must list positive rates")
        if not (math.isfinite(self.transport_delay_s) and self.transport_delay_s >= 0):
            raise ValueError("transport_delay_s must be finite and >= 0")

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "n_gauges": self.n_gauges,
            "gauge_positions_m": list(self.gauge_positions_m),
            "encoder_counts_per_rev": self.encoder_counts_per_rev,
            "torque_limit_nm": self.torque_limit_nm,
            "rates_hz": list(self.rates_hz),
            "realtime": self.realtime,
            "device": self.device,
            "firmware": self.firmware,
            "transport_delay_s": self.transport_delay_s,
            **({"extra": self.extra} if self.extra else {}),
        }


class Backend(Protocol):
    """What the control loop needs from a rig (``HardwareBackend`` implements it).

    ``params``: the rig's physical parameters when the backend knows them (a sim rig does),
    else None (the loop then designs on the paper rig).
    """

    params: FlexLinkParams | None
    last_error: str

    @property
    def state(self) -> BackendState: ...

    @property
    def capabilities(self) -> Capabilities: ...

    def configure(self) -> Capabilities: ...

    def activate(self) -> None: ...

    def deactivate(self) -> None: ...

    def close(self) -> None: ...

    def read(self) -> Reading: ...

    def write(self, torque_nm: float) -> None: ...

    def now(self) -> float: ...

    def advance(self, dt: float) -> None: ...


class HardwareBackend(abc.ABC):
    """Base class enforcing the lifecycle; subclasses implement the ``_do_*`` hooks."""

    #: the rig's physical parameters, when the backend knows them (subclasses set it)
    params: FlexLinkParams | None = None

    def __init__(self) -> None:
        self._state = BackendState.UNCONFIGURED
        self._capabilities: Capabilities | None = None
        self.last_error: str = ""

    # --- lifecycle -----------------------------------------------------------------------
    @property
    def state(self) -> BackendState:
        return self._state

    @property
    def capabilities(self) -> Capabilities:
        if self._capabilities is None:
            raise BackendStateError("capabilities are known after configure()")
        return self._capabilities

    def configure(self) -> Capabilities:
        """Open communication. Allowed from UNCONFIGURED and ERROR (recovery)."""
        if self._state not in (BackendState.UNCONFIGURED, BackendState.ERROR):
            raise BackendStateError(f"configure() not allowed in state {self._state.value}")
        try:
            self._capabilities = self._do_configure()
        except Exception as exc:
            self._fail(exc)
            raise BackendError(f"configure failed: {exc}") from exc
        self._state = BackendState.INACTIVE
        self.last_error = ""
        return self._capabilities

    def activate(self) -> None:
        """Enable the amplifier; writes allowed afterwards."""
        if self._state is not BackendState.INACTIVE:
            raise BackendStateError(f"activate() not allowed in state {self._state.value}")
        try:
            self._do_activate()
        except Exception as exc:
            self._fail(exc)
            raise BackendError(f"activate failed: {exc}") from exc
        self._state = BackendState.ACTIVE

    def deactivate(self) -> None:
        """Write the safe command and disable the amplifier. A no-op outside ACTIVE."""
        if self._state is not BackendState.ACTIVE:
            return
        try:
            self._do_deactivate()
        except Exception as exc:
            self._fail(exc)
            raise BackendError(f"deactivate failed: {exc}") from exc
        self._state = BackendState.INACTIVE

    def close(self) -> None:
        """Leave the device safe and release it. Always safe to call."""
        try:
            if self._state is BackendState.ACTIVE:
                self._do_deactivate()
        except Exception:  # noqa: BLE001 - closing must not raise on a dead link
            pass
        finally:
            try:
                self._do_close()
            finally:
                self._state = BackendState.UNCONFIGURED

    # --- real-time path ------------------------------------------------------------------
    def read(self) -> Reading:
        """One measurement. Allowed in INACTIVE and ACTIVE."""
        if self._state not in (BackendState.INACTIVE, BackendState.ACTIVE):
            raise BackendStateError(f"read() not allowed in state {self._state.value}")
        try:
            return self._do_read()
        except Exception as exc:
            self._fail(exc)
            raise _as_backend_error(exc) from exc

    def write(self, torque_nm: float) -> None:
        """Command a torque [N m]. Only allowed while ACTIVE."""
        if self._state is not BackendState.ACTIVE:
            raise BackendStateError(f"write() not allowed in state {self._state.value}")
        if not math.isfinite(torque_nm):
            raise ValueError("torque must be finite")
        try:
            self._do_write(torque_nm)
        except Exception as exc:
            self._fail(exc)
            raise _as_backend_error(exc) from exc

    # --- time ----------------------------------------------------------------------------
    def now(self) -> float:
        """The backend's clock [s]; the loop paces against it (virtual on an offline sim)."""
        return time.monotonic()

    def advance(self, dt: float) -> None:  # noqa: B027 - optional hook
        """Virtual-time backends move their clock by dt; real ones ignore it."""

    # --- hooks ---------------------------------------------------------------------------
    @abc.abstractmethod
    def _do_configure(self) -> Capabilities: ...

    @abc.abstractmethod
    def _do_activate(self) -> None: ...

    @abc.abstractmethod
    def _do_deactivate(self) -> None: ...

    @abc.abstractmethod
    def _do_read(self) -> Reading: ...

    @abc.abstractmethod
    def _do_write(self, torque_nm: float) -> None: ...

    def _do_close(self) -> None:  # noqa: B027 - optional hook
        """Release OS resources (ports, threads)."""

    def _do_safe(self) -> None:  # noqa: B027 - optional hook
        """Best-effort safe command on failure (zero torque, amplifier off)."""

    def _fail(self, exc: BaseException) -> None:
        self.last_error = f"{type(exc).__name__}: {exc}"
        self._state = BackendState.ERROR
        try:
            self._do_safe()
        except Exception:  # noqa: BLE001 - the link may be dead; the device watchdog covers it
            pass


def _as_backend_error(exc: BaseException) -> BackendError:
    if isinstance(exc, BackendError):
        return exc
    if isinstance(exc, OSError | EOFError | TimeoutError):
        return DeviceLostError(str(exc) or type(exc).__name__)
    return BackendError(f"{type(exc).__name__}: {exc}")
