"""Physical parameters of the single-link flexible arm, in SI units.

The defaults are the paper's rig (Table 1) with the corrections of PHYSICS.md §1:
I_A = b·h³/12 = 6.7746e-11 m⁴ (the table's 3.20e-10 is a typo), b_R in N·m·s/rad, ζᵢ as
dimensionless modal damping ratios, hub radius 0 m. Every derived quantity (EI, ρA, mode shapes,
frequencies, coupling terms) is computed from these fields, never typed in twice.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

__all__ = ["FlexLinkParams", "PAPER_GAUGE_POSITIONS_M"]

# Zeros of the 4th clamped-free mode's curvature on a 1 m beam (PHYSICS.md §7). Used as the
# default placement; FlexLinkParams.paper() keeps them, other lengths scale them.
PAPER_GAUGE_POSITIONS_M: tuple[float, float, float] = (0.094436, 0.355912, 0.641662)


@dataclass(frozen=True)
class FlexLinkParams:
    """Parameters of the hub + clamped-free beam rig. All SI.

    Geometry of the beam: bending happens in the plane of motion, across the thickness h.
    """

    beam_length: float = 1.0  # [m] L
    beam_width: float = 0.0254  # [m] b
    beam_thickness: float = 0.003175  # [m] h
    density: float = 2700.0  # [kg/m^3] ρ
    youngs_modulus: float = 68e9  # [Pa] E
    hub_inertia: float = 27.059e-4  # [kg m^2] I_h (shaft + clamp)
    hub_radius: float = 0.0  # [m] R, clamp offset from the rotation axis
    hub_friction: float = 0.01  # [N m s/rad] b_R, viscous
    damping_ratios: tuple[float, ...] = (0.001, 0.001, 0.001)  # [-] ζᵢ; last one repeats
    payload_mass: float = 0.0  # [kg] point mass at the tip
    payload_inertia: float = 0.0  # [kg m^2] payload inertia about its own centre
    gauge_positions: tuple[float, ...] = PAPER_GAUGE_POSITIONS_M  # [m] from the clamp
    gauge_factor: float = 2.1  # [-] ΔR/R per unit strain
    bridge_excitation: float = 5.0  # [V] quarter bridge excitation
    amplifier_gain: float = 500.0  # [V/V] instrumentation amplifier
    adc_range: float = 10.0  # [V] symmetric ±range of the strain ADC
    adc_bits: int = 16  # [-] strain ADC resolution
    torque_limit: float = 5.0  # [N m] actuator saturation
    encoder_counts_per_rev: int = 4096  # [counts/rev] after quadrature decoding
    name: str = field(default="paper rig", compare=False)

    def __post_init__(self) -> None:
        positive = (
            "beam_length",
            "beam_width",
            "beam_thickness",
            "density",
            "youngs_modulus",
            "hub_inertia",
            "gauge_factor",
            "bridge_excitation",
            "amplifier_gain",
            "adc_range",
            "torque_limit",
        )
        non_negative = ("hub_radius", "hub_friction", "payload_mass", "payload_inertia")
        for name in positive + non_negative:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ValueError(f"{name} must be a real number, got {value!r}")
            if not math.isfinite(value):
                raise ValueError(f"{name} must be finite, got {value!r}")
            if name in positive and value <= 0:
                raise ValueError(f"{name} must be > 0, got {value!r}")
            if name in non_negative and value < 0:
                raise ValueError(f"{name} must be >= 0, got {value!r}")
        if not isinstance(self.adc_bits, int) or not 1 <= self.adc_bits <= 32:
            raise ValueError(f"adc_bits must be an integer in [1, 32], got {self.adc_bits!r}")
        if not isinstance(self.encoder_counts_per_rev, int) or self.encoder_counts_per_rev < 4:
            raise ValueError(
                "encoder_counts_per_rev must be an integer >= 4, "
                f"got {self.encoder_counts_per_rev!r}"
            )
        ratios = tuple(self.damping_ratios)
        if not ratios:
            raise ValueError("damping_ratios must hold at least one ratio")
        for z in ratios:
            if not isinstance(z, int | float) or not math.isfinite(z) or not 0 <= z < 1:
                raise ValueError(f"damping_ratios must be finite and in [0, 1), got {z!r}")
        object.__setattr__(self, "damping_ratios", tuple(float(z) for z in ratios))
        gauges = tuple(self.gauge_positions)
        if not gauges:
            raise ValueError("gauge_positions must hold at least one gauge")
        for r in gauges:
            if not isinstance(r, int | float) or not math.isfinite(r):
                raise ValueError(f"gauge_positions must be finite numbers, got {r!r}")
            if not 0 <= r < self.beam_length:
                raise ValueError(
                    f"gauge_positions must lie on the beam, 0 <= r < {self.beam_length} m; got {r}"
                )
        object.__setattr__(self, "gauge_positions", tuple(float(r) for r in gauges))

    # --- presets -------------------------------------------------------------------------
    @classmethod
    def paper(cls) -> FlexLinkParams:
        """Table 1 of the paper, corrected as PHYSICS.md §1 says."""
        return cls()

    def replace(self, **changes: Any) -> FlexLinkParams:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> FlexLinkParams:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown parameter(s): {', '.join(sorted(unknown))}")
        return cls(**data)

    # --- derived quantities --------------------------------------------------------------
    @property
    def area(self) -> float:
        """Cross-section A = b·h [m^2]."""
        return self.beam_width * self.beam_thickness

    @property
    def second_moment(self) -> float:
        """I_A = b·h³/12 [m^4], bending across the thickness."""
        return self.beam_width * self.beam_thickness**3 / 12.0

    @property
    def linear_density(self) -> float:
        """ρA [kg/m]."""
        return self.density * self.area

    @property
    def flexural_rigidity(self) -> float:
        """EI [N m^2]."""
        return self.youngs_modulus * self.second_moment

    @property
    def beam_mass(self) -> float:
        """ρAL [kg]."""
        return self.linear_density * self.beam_length

    @property
    def total_inertia(self) -> float:
        """J_t = I_h + ρA[(R+L)³ − R³]/3 + payload about the axis [kg m^2] (undeformed beam)."""
        R, L = self.hub_radius, self.beam_length
        return (
            self.hub_inertia
            + self.linear_density * ((R + L) ** 3 - R**3) / 3.0
            + self.payload_mass * (R + L) ** 2
            + self.payload_inertia
        )

    @property
    def encoder_resolution(self) -> float:
        """One encoder count [rad]."""
        return 2.0 * math.pi / self.encoder_counts_per_rev

    @property
    def strain_to_volts(self) -> float:
        """Quarter-bridge output after the amplifier per unit strain [V]: GF·V_ex·G/4."""
        return self.gauge_factor * self.bridge_excitation * self.amplifier_gain / 4.0

    def damping_ratio(self, mode_index: int) -> float:
        """ζ of mode i (0-based); the last given ratio repeats for higher modes."""
        r = self.damping_ratios
        return r[mode_index] if mode_index < len(r) else r[-1]
