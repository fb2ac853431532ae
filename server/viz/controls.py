"""Each viewer's own view settings, and the rule that checks every value a client sends.

The 3D view is shared by everyone who opens the console, lease or not, so no viewer's control
may change what the others see: each websocket client gets its own GUI (viser's client-scoped
``client.gui``) and its own ``ViewerPrefs``. Values arrive from the network and are untrusted:
``ControlSpec.clamp`` turns NaN, ±inf or a non-number into the control's last good value and
pins anything else into the control's range.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

__all__ = ["ControlSpec", "ViewerPrefs", "EXAGGERATION", "STRAIN_RANGE_UE"]


@dataclass(frozen=True)
class ControlSpec:
    """A numeric control: label, range, step and default (in the control's display unit)."""

    label: str
    min: float
    max: float
    step: float
    default: float
    hint: str = ""

    def clamp(self, value: Any, last: float | None = None) -> float:
        """``value`` pinned into [min, max]; a non-finite or non-numeric value gives ``last``
        (or the default)."""
        fallback = self.default if last is None else last
        try:
            v = float(value)
        except (TypeError, ValueError, OverflowError):
            return fallback
        if not math.isfinite(v):
            return fallback
        return min(max(v, self.min), self.max)


EXAGGERATION = ControlSpec(
    "Deflection ×", 1.0, 50.0, 1.0, 1.0, "Exaggerate the beam's deflection (your view only)"
)
STRAIN_RANGE_UE = ControlSpec(
    "Gauge range µε",
    20.0,
    2000.0,
    10.0,
    300.0,  # = DEFAULT_STRAIN_SCALE in µε, written out so the comparison below is exact
    "Strain at which the gauge markers saturate (red tension, blue compression; your view only)",
)


@dataclass(frozen=True)
class ViewerPrefs:
    """One viewer's drawing settings. ``exaggeration`` [-], ``strain_scale`` [-] (strain at
    which the gauge colours saturate, as set in µε), ghost and trail shown or not."""

    exaggeration: float = EXAGGERATION.default
    strain_range_ue: float = STRAIN_RANGE_UE.default
    ghost: bool = True
    trail: bool = True

    @property
    def draws_own_beam(self) -> bool:
        """Whether this viewer needs its own beam, gauges and trail (it sees the shared ones
        while its settings are the defaults)."""
        return (
            self.exaggeration != EXAGGERATION.default
            or self.strain_range_ue != STRAIN_RANGE_UE.default
        )

    @property
    def strain_scale(self) -> float:
        """[-] strain at which the gauge colours saturate."""
        return self.strain_range_ue * 1e-6

    def with_exaggeration(self, value: Any) -> ViewerPrefs:
        return replace(self, exaggeration=EXAGGERATION.clamp(value, self.exaggeration))

    def with_strain_range_ue(self, value: Any) -> ViewerPrefs:
        return replace(self, strain_range_ue=STRAIN_RANGE_UE.clamp(value, self.strain_range_ue))
