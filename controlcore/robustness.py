"""Margins over a family of true rigs, the controller designed on the nominal one.

A real rig is never its design model. ``family_margins`` designs a controller once per
(delay, encoder) on the nominal model, as a lab would (the delay and the encoder are
instruments it knows; the beam, hub and payload it does not), and closes the sampled loop
(``controlcore.margins``) on every plant of a ``Family``:

- payload at the tip 0–100 g, modal damping ×0.5–×3, stiffness EI ±5 % (Young's modulus),
  hub inertia ±10 %: what the design does not know;
- transport delay 0–2 ms, plus 3 ms on the nominal plant: the predictor is redesigned for each
  rig's own delay (``ControllerChoice.design_delay_s`` holds it fixed instead);
- encoder 1024–65536 counts/rev: enters the design (the observer's noise model), not the plant;
- gauge noise 0–10 mV: a linear loop without noise does not see it. It is kept in the
  family's description for the time-domain checks (``Family.gauge_noise_v``), and no plant of
  the scan differs by it.

The grid is cheap on purpose: the nominal point, every axis's ends and centre one at a time,
and every corner of the axes that change the loop (2⁶ = 64), the extra nominal delays: about
80 plants. The spectral radius of each costs one eigen-decomposition (~2 ms); the full
``margins`` scan (~0.15 s) runs on the nominal plant and on the ``n_margins`` plants of
largest spectral radius (``n_margins=None``: on all). The report's worst delay and gain
margins are over the plants scanned that way; ``worst`` is over all of them.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field, replace
from typing import Any

from .controllers.choice import ControllerChoice
from .margins import Margins, closed_loop, margins, spectral_radius
from .model import FlexLinkModel
from .params import FlexLinkParams

__all__ = ["Family", "FamilyPlant", "PlantMargins", "FamilyMargins", "family_margins"]


@dataclass(frozen=True)
class FamilyPlant:
    """One true rig of the family, as changes to the nominal one (SI; factors are ratios)."""

    payload_mass: float = 0.0  # [kg] at the tip
    damping_scale: float = 1.0  # [-] factor on every modal damping ratio
    ei_scale: float = 1.0  # [-] factor on the bending stiffness EI (Young's modulus)
    hub_inertia_scale: float = 1.0  # [-] factor on the hub inertia
    delay_s: float = 0.001  # [s] transport delay
    encoder_counts_per_rev: int = 4096  # [counts/rev]
    gauge_noise_v: float = 0.0  # [V] rms per channel (time domain only)

    def params(self, nominal: FlexLinkParams) -> FlexLinkParams:
        """The truth: ``nominal`` with this plant's changes."""
        return nominal.replace(
            payload_mass=nominal.payload_mass + self.payload_mass,
            damping_ratios=tuple(z * self.damping_scale for z in nominal.damping_ratios),
            youngs_modulus=nominal.youngs_modulus * self.ei_scale,
            hub_inertia=nominal.hub_inertia * self.hub_inertia_scale,
            encoder_counts_per_rev=self.encoder_counts_per_rev,
        )

    def design_params(self, nominal: FlexLinkParams) -> FlexLinkParams:
        """What the controller is designed on: the nominal rig with this rig's encoder."""
        return nominal.replace(encoder_counts_per_rev=self.encoder_counts_per_rev)

    def to_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass(frozen=True)
class Family:
    """The axes of the family: each a (low, centre, high) triple; ``nominal`` is the design
    point (the centre except for the payload, whose nominal is none)."""

    payload_mass: tuple[float, float, float] = (0.0, 0.05, 0.1)  # [kg]
    damping_scale: tuple[float, float, float] = (0.5, 1.0, 3.0)
    ei_scale: tuple[float, float, float] = (0.95, 1.0, 1.05)
    hub_inertia_scale: tuple[float, float, float] = (0.9, 1.0, 1.1)
    delay_s: tuple[float, float, float] = (0.0, 0.001, 0.002)  # [s]
    encoder_counts_per_rev: tuple[int, int, int] = (1024, 4096, 65536)
    gauge_noise_v: tuple[float, float, float] = (0.0, 0.005, 0.01)  # [V] time domain only
    #: extra delays [s] tried on the nominal plant only
    nominal_delays_s: tuple[float, ...] = (0.003,)
    nominal: FamilyPlant = field(default_factory=FamilyPlant)

    #: the axes that change the linear loop (gauge noise does not)
    LOOP_AXES = (
        "payload_mass",
        "damping_scale",
        "ei_scale",
        "hub_inertia_scale",
        "delay_s",
        "encoder_counts_per_rev",
    )

    def plants(self) -> list[FamilyPlant]:
        """Nominal, each axis's points one at a time, all corners, extra nominal delays."""
        out: list[FamilyPlant] = [self.nominal]
        for axis in self.LOOP_AXES:
            for v in getattr(self, axis):
                out.append(replace(self.nominal, **{axis: v}))
        ends = [(getattr(self, a)[0], getattr(self, a)[2]) for a in self.LOOP_AXES]
        for combo in itertools.product(*ends):
            out.append(replace(self.nominal, **dict(zip(self.LOOP_AXES, combo, strict=True))))
        out += [replace(self.nominal, delay_s=d) for d in self.nominal_delays_s]
        seen: set[FamilyPlant] = set()
        unique = []
        for p in out:
            if p not in seen:
                seen.add(p)
                unique.append(p)
        return unique

    def to_dict(self) -> dict[str, Any]:
        out = {a: list(getattr(self, a)) for a in (*self.LOOP_AXES, "gauge_noise_v")}
        out["nominal_delays_s"] = list(self.nominal_delays_s)
        out["nominal"] = self.nominal.to_dict()
        return out


@dataclass(frozen=True)
class PlantMargins:
    """One plant's result: the spectral radius, and the full margins if scanned."""

    plant: FamilyPlant
    spectral_radius: float
    margins: Margins | None = None

    @property
    def extra_delay_s(self) -> float | None:
        """[s] delay the loop still survives on top of this rig's own (None: not scanned)."""
        if self.margins is None:
            return None
        return self.margins.delay_margin_s - self.plant.delay_s

    def to_dict(self) -> dict[str, Any]:
        m = self.margins
        extra = self.extra_delay_s
        return {
            "plant": self.plant.to_dict(),
            "spectral_radius": self.spectral_radius,
            "stable": self.spectral_radius < 1.0,
            "delay_margin_s": None if m is None else _num(m.delay_margin_s),
            "extra_delay_margin_s": None if extra is None else _num(extra),
            "gain_margin": None if m is None else _num(m.gain_margin),
            "gain_margin_low": None if m is None else m.gain_margin_low,
        }


@dataclass(frozen=True)
class FamilyMargins:
    """The scan of one controller over a family (see the module docstring)."""

    controller: str
    gains: dict[str, Any]
    rate_hz: float
    design_delay_s: float | None
    family: Family
    results: tuple[PlantMargins, ...]

    @property
    def worst(self) -> PlantMargins:
        """The plant of largest spectral radius (over every plant)."""
        return max(self.results, key=lambda r: r.spectral_radius)

    @property
    def stable_everywhere(self) -> bool:
        return self.worst.spectral_radius < 1.0

    def _scanned(self) -> list[PlantMargins]:
        return [r for r in self.results if r.margins is not None]

    @property
    def worst_delay(self) -> PlantMargins:
        """The scanned plant with the least delay to spare beyond its own."""
        # an unstable plant has no delay to spare: it ranks first
        return min(self._scanned(), key=lambda r: (r.spectral_radius < 1.0, r.extra_delay_s))

    @property
    def worst_gain(self) -> PlantMargins:
        """The scanned plant with the smallest (upper) gain margin, unstable ones first."""
        return min(
            self._scanned(),
            key=lambda r: (r.spectral_radius < 1.0, r.margins.gain_margin),  # type: ignore[union-attr]
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (inf as None)."""
        nominal = next(r for r in self.results if r.plant == self.family.nominal)
        return {
            "controller": self.controller,
            "gains": self.gains,
            "rate_hz": self.rate_hz,
            "design_delay_s": self.design_delay_s,
            "family": self.family.to_dict(),
            "n_plants": len(self.results),
            "n_scanned": len(self._scanned()),
            "stable_everywhere": self.stable_everywhere,
            "nominal": nominal.to_dict(),
            "worst": {
                "spectral_radius": self.worst.to_dict(),
                "delay_margin": self.worst_delay.to_dict(),
                "gain_margin": self.worst_gain.to_dict(),
            },
            "unstable_plants": [r.to_dict() for r in self.results if r.spectral_radius >= 1.0],
        }


def _num(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def family_margins(
    controller: ControllerChoice | str,
    gains: dict[str, Any] | None = None,
    *,
    family: Family | None = None,
    nominal: FlexLinkParams | None = None,
    rate_hz: float = 1000.0,
    n_modes: int = 5,
    design_modes: int = 3,
    n_margins: int | None = 6,
) -> FamilyMargins:
    """Scan ``controller`` (a ``ControllerChoice``, or a name with ``gains``) over ``family``.

    Each plant is the ``n_modes`` truth of ``FamilyPlant.params(nominal)``; the controller is
    designed on the ``design_modes`` model of the nominal rig with that plant's encoder, for
    that plant's delay unless the choice holds ``design_delay_s``. ``n_margins``: how many of
    the least stable plants (besides the nominal one) get the full ``margins`` scan (None: all).
    """
    choice = (
        controller
        if isinstance(controller, ControllerChoice)
        else ControllerChoice(name=controller, gains=gains or {})
    )
    family = family or Family()
    nominal = nominal or FlexLinkParams.paper()
    dt = 1.0 / float(rate_hz)
    designs: dict[tuple[float, int], Any] = {}
    forms: dict[tuple[float, int], Any] = {}

    def designed(p: FamilyPlant) -> Any:
        key = (p.delay_s, p.encoder_counts_per_rev)
        if key not in designs:
            model = FlexLinkModel(p.design_params(nominal), design_modes)
            designs[key] = choice.build(model, dt, delay_s=p.delay_s)
            forms[key] = designs[key].linear_form()
        return designs[key]

    truths: dict[FamilyPlant, FlexLinkModel] = {}
    rhos: list[tuple[FamilyPlant, float]] = []
    for p in family.plants():
        designed(p)
        truths[p] = FlexLinkModel(p.params(nominal), n_modes)
        form = forms[(p.delay_s, p.encoder_counts_per_rev)]
        rhos.append((p, spectral_radius(closed_loop(truths[p], form, dt, p.delay_s).A)))
    order = sorted(range(len(rhos)), key=lambda i: -rhos[i][1])
    scan = set(order if n_margins is None else order[:n_margins])
    scan.add(next(i for i, (p, _) in enumerate(rhos) if p == family.nominal))
    results = []
    for i, (p, rho) in enumerate(rhos):
        m = margins(truths[p], designed(p), rate_hz, p.delay_s) if i in scan else None
        results.append(PlantMargins(p, rho, m))
    return FamilyMargins(
        controller=choice.name,
        gains=dict(choice.resolved_gains().model_dump()),
        rate_hz=float(rate_hz),
        design_delay_s=choice.design_delay_s,
        family=family,
        results=tuple(results),
    )
