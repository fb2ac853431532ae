"""Named records that travel along the data path, one cycle at a time.

    backend.read() -> Reading -> Estimator.update() -> Measurement -> controller.update(m, ref)

``Reading`` is what a rig can sense (encoder, gauge voltages and their calibrated strains,
status). ``Measurement`` adds the estimates built from it (rates, modal coordinates, tip
deflection, root moment). Controllers only ever see a ``Measurement``: never the simulator's
hidden state. ``RefSample`` is a reference's value and first two derivatives at one instant.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any, Literal, get_args

import numpy as np
import numpy.typing as npt

__all__ = [
    "DeviceStatus",
    "Mode",
    "Reading",
    "Measurement",
    "RefSample",
    "Signal",
    "SampleSchema",
    "SampleLayout",
]

FloatArray = npt.NDArray[np.float64]


class Mode(enum.IntEnum):
    """Supervisor mode; its code is the ``mode`` column of every sample (see ``safety``)."""

    IDLE = 0
    RUNNING = 1
    FAULT = 2
    ESTOP = 3


class DeviceStatus(enum.IntFlag):
    """Status bits a backend reports with each reading (also the wire protocol's flags)."""

    OK = 0
    AMP_ENABLED = 1 << 0  # amplifier enabled: the device applies commanded torque
    WATCHDOG_TRIPPED = 1 << 1  # device zeroed its output: no valid command for 50 ms
    ADC_CLIPPED = 1 << 2  # a gauge channel hit the ADC rail
    ENCODER_FAULT = 1 << 3  # quadrature error (impossible transition)
    STALE = 1 << 4  # the reading is older than one period (lost or late frame)
    COMM_ERROR = 1 << 5  # CRC or framing errors since the last reading
    DEVICE_FAULT = 1 << 6  # device-side fault latched (over-current, e-stop input)
    DISCONNECTED = 1 << 7  # the link to the device is gone


#: Status bits that make a reading unusable for control (the supervisor faults on them).
UNUSABLE_STATUS = (
    DeviceStatus.ENCODER_FAULT
    | DeviceStatus.STALE
    | DeviceStatus.DEVICE_FAULT
    | DeviceStatus.DISCONNECTED
)


@dataclass(slots=True)
class Reading:
    """One raw sample from a backend. SI except where a unit says otherwise."""

    t: float  # [s] backend clock (monotonic on hardware, virtual on an offline sim)
    hub_angle: float  # [rad] from the encoder (already quantised)
    strains: FloatArray  # [-] calibrated strain per gauge, shape (n_gauges,)
    encoder_counts: int = 0  # [counts] raw
    gauge_volts: FloatArray = field(default_factory=lambda: np.zeros(0))  # [V] raw ADC
    status: DeviceStatus = DeviceStatus.OK
    seq: int = 0  # frame or cycle counter, to spot gaps


@dataclass(slots=True)
class Measurement:
    """What a controller may use: sensed values and estimates from them (updated in place)."""

    t: float = 0.0  # [s]
    hub_angle: float = 0.0  # [rad] θ from the encoder
    hub_rate: float = 0.0  # [rad/s] θ̇ estimate
    strains: FloatArray = field(default_factory=lambda: np.zeros(3))  # [-]
    modal: FloatArray = field(default_factory=lambda: np.zeros(3))  # [m] q̂
    modal_rate: FloatArray = field(default_factory=lambda: np.zeros(3))  # [m/s] q̂̇
    tip_deflection: float = 0.0  # [m] ŵ(L)
    tip_angle: float = 0.0  # [rad] θ + ŵ(L)/(R+L)
    root_moment: float = 0.0  # [N m] M̂₀
    valid: bool = True  # all inputs finite and the reading usable
    status: DeviceStatus = DeviceStatus.OK


@dataclass(slots=True)
class RefSample:
    """A reference at one instant: value [rad], rate [rad/s], acceleration [rad/s²]."""

    value: float = 0.0
    rate: float = 0.0
    accel: float = 0.0


SignalKind = Literal["time", "true", "measured", "estimate", "command", "status", "timing"]
SIGNAL_KINDS: tuple[str, ...] = get_args(SignalKind)


@dataclass(frozen=True)
class Signal:
    """One named column of the sample stream: its unit (SI, "1" for dimensionless) and kind.

    kind: "time"; "true" (the simulator's hidden state, never seen by a controller);
    "measured" (from a sensor); "estimate" (built from measurements); "command" (reference and
    torques); "status" (supervisor mode); "timing" (loop timing).
    """

    name: str
    unit: str
    kind: SignalKind
    description: str

    def __post_init__(self) -> None:
        if self.kind not in SIGNAL_KINDS:
            raise ValueError(f"kind must be one of {SIGNAL_KINDS}, got {self.kind!r}")

    def to_json(self) -> dict[str, str]:
        return {
            "name": self.name,
            "unit": self.unit,
            "kind": self.kind,
            "description": self.description,
        }


_HEAD = (
    Signal("t", "s", "time", "loop time at the cycle's deadline"),
    Signal("hub_angle", "rad", "measured", "hub angle θ from the encoder"),
    Signal("hub_rate", "rad/s", "estimate", "hub rate θ̇ estimate"),
    Signal("tip_deflection", "m", "estimate", "tip deflection ŵ(L) from the gauges"),
    Signal("tip_angle", "rad", "estimate", "tip angle θ + ŵ(L)/(R+L)"),
    Signal("root_moment", "N m", "estimate", "root bending moment M̂₀ from the gauges"),
)
_TAIL = (
    Signal("torque", "N m", "command", "torque applied (after the supervisor)"),
    Signal("torque_requested", "N m", "command", "torque the controller asked for"),
    Signal("reference", "rad", "command", "reference hub angle"),
    Signal("reference_rate", "rad/s", "command", "reference hub rate"),
    Signal("mode", "1", "status", "supervisor mode code (to_json's mode_names)"),
    Signal("exec_time", "s", "timing", "compute time of the cycle, read to publish"),
    Signal("period_error", "s", "timing", "cycle start minus its deadline"),
)


class SampleSchema:
    """The columns of one logged/streamed sample, a flat float64 row, each a ``Signal``.

    The one definition used by the loop (it writes through ``index``), the ring buffer, the
    recorder (CSV header and units), the stream and the console (``to_json()``, served at
    ``GET /api/schema``). ``strain_{j}`` per gauge (dimensionless, unit "1"; the console shows
    µε), ``q_{i}`` the modal estimate [m].
    """

    def __init__(self, n_gauges: int = 3, n_modal: int = 3) -> None:
        if n_gauges < 0 or n_modal < 0:
            raise ValueError("n_gauges and n_modal must be >= 0")
        self.n_gauges = int(n_gauges)
        self.n_modal = int(n_modal)
        strains = tuple(
            Signal(f"strain_{j}", "1", "measured", f"surface strain at gauge {j}")
            for j in range(self.n_gauges)
        )
        modes = tuple(
            Signal(f"q_{i}", "m", "estimate", f"modal coordinate {i} estimate")
            for i in range(self.n_modal)
        )
        self.columns: tuple[Signal, ...] = _HEAD + strains + modes + _TAIL
        self.names: tuple[str, ...] = tuple(c.name for c in self.columns)
        self.index: dict[str, int] = {name: k for k, name in enumerate(self.names)}
        self.width = len(self.names)
        self.strain_slice = slice(len(_HEAD), len(_HEAD) + self.n_gauges)
        self.modal_slice = slice(self.strain_slice.stop, self.strain_slice.stop + self.n_modal)
        self._by_name = {c.name: c for c in self.columns}

    def signal(self, name: str) -> Signal:
        return self._by_name[name]

    def unit(self, name: str) -> str:
        return self._by_name[name].unit

    def row_to_dict(self, row: npt.ArrayLike) -> dict[str, float]:
        r = np.asarray(row, dtype=float)
        return {name: float(r[k]) for k, name in enumerate(self.names)}

    def to_json(self) -> dict[str, Any]:
        return {
            "columns": [c.to_json() for c in self.columns],
            "width": self.width,
            "n_gauges": self.n_gauges,
            "n_modal": self.n_modal,
            "modes": list(self.names[self.modal_slice]),
            "strains": list(self.names[self.strain_slice]),
            "mode_names": [m.name for m in Mode],  # index = the mode column's code
        }

    def __eq__(self, other: object) -> bool:
        return isinstance(other, SampleSchema) and self.columns == other.columns

    def __hash__(self) -> int:
        return hash(self.columns)

    def __repr__(self) -> str:
        return f"SampleSchema(n_gauges={self.n_gauges}, n_modal={self.n_modal})"


#: Old name, kept until every user moved to ``SampleSchema``.
SampleLayout = SampleSchema
