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

import numpy as np
import numpy.typing as npt

__all__ = ["DeviceStatus", "Reading", "Measurement", "RefSample", "SampleLayout"]

FloatArray = npt.NDArray[np.float64]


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


class SampleLayout:
    """Column layout of one logged/streamed sample, as a flat float64 row.

    Used by the ring buffer, the recorder (CSV header) and the stream. ``strain_{j}`` are per
    gauge (dimensionless), ``q_{i}`` the modal estimate [m].
    """

    BASE = (
        "t",  # [s]
        "hub_angle",  # [rad]
        "hub_rate",  # [rad/s]
        "tip_deflection",  # [m]
        "tip_angle",  # [rad]
        "root_moment",  # [N m]
    )
    TAIL = (
        "torque",  # [N m] applied (after the supervisor)
        "torque_requested",  # [N m] what the controller asked for
        "reference",  # [rad]
        "reference_rate",  # [rad/s]
        "mode",  # supervisor mode code (see safety.Mode)
        "exec_time",  # [s] compute time of the cycle
        "period_error",  # [s] start time minus its deadline
    )

    def __init__(self, n_gauges: int = 3, n_modal: int = 3) -> None:
        self.n_gauges = n_gauges
        self.n_modal = n_modal
        self.names: tuple[str, ...] = (
            self.BASE
            + tuple(f"strain_{j}" for j in range(n_gauges))
            + tuple(f"q_{i}" for i in range(n_modal))
            + self.TAIL
        )
        self.index = {name: k for k, name in enumerate(self.names)}
        self.width = len(self.names)
        self.strain_slice = slice(len(self.BASE), len(self.BASE) + n_gauges)
        self.modal_slice = slice(self.strain_slice.stop, self.strain_slice.stop + n_modal)

    def row_to_dict(self, row: npt.ArrayLike) -> dict[str, float]:
        r = np.asarray(row, dtype=float)
        return {name: float(r[k]) for k, name in enumerate(self.names)}
