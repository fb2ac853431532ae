"""Hardware backends behind one lifecycle contract (``hw.base``), and a registry to build them.

    make_backend("sim", clock="virtual", actuator={"backlash_rad": 0.03})
    make_backend("serial", port="/dev/ttyACM0", rate_hz=500)

- ``sim``: ``SimRig`` — the controlcore plant, sensor chain and actuator non-idealities.
- ``serial``: ``SerialRig`` — a FlexLink DAQ board (or ``hw.emulator``) over pyserial, speaking
  the protocol of ``hw/PROTOCOL.md``.
"""

from __future__ import annotations

from typing import Any

from .base import (
    BackendError,
    BackendState,
    BackendStateError,
    Capabilities,
    DeviceLostError,
    HardwareBackend,
)
from .serial_rig import SerialRig
from .sim import ActuatorOptions, SimRig

__all__ = [
    "ActuatorOptions",
    "BackendError",
    "BackendState",
    "BackendStateError",
    "Capabilities",
    "DeviceLostError",
    "HardwareBackend",
    "SerialRig",
    "SimRig",
    "backend_kinds",
    "make_backend",
]

_KINDS: dict[str, type[HardwareBackend]] = {"sim": SimRig, "serial": SerialRig}


def backend_kinds() -> tuple[str, ...]:
    """Names ``make_backend`` accepts."""
    return tuple(_KINDS)


def make_backend(kind: str, **options: Any) -> HardwareBackend:
    """Build an (unconfigured) backend by name with its constructor options.

    ``sim`` accepts ``SimRig``'s keywords; ``actuator`` may be a dict of ``ActuatorOptions``
    fields. ``serial`` needs ``port`` and accepts ``SerialRig``'s keywords. Unknown kinds and
    options raise ``ValueError`` (the server maps it to 422).
    """
    try:
        cls = _KINDS[kind]
    except KeyError:
        raise ValueError(f"unknown backend {kind!r}; choose from {sorted(_KINDS)}") from None
    if kind == "sim" and isinstance(options.get("actuator"), dict):
        options["actuator"] = ActuatorOptions(**options["actuator"])
    if kind == "serial" and not options.get("port"):
        raise ValueError("the serial backend needs port=... (a device path or emulator link)")
    try:
        return cls(**options)
    except TypeError as exc:
        raise ValueError(f"bad options for backend {kind!r}: {exc}") from exc
