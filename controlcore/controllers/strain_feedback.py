"""``strain_feedback``: PD on the hub plus feedback of the beam's root bending moment.

Two variants (PHYSICS.md §6; the paper's (27) is garbled as printed):

``variant="linear"`` (default, provably stable)
    τ = kp·(θ_d − θ) + kv·(θ̇_d − θ̇) + g·M̂₀
    with M̂₀ [N m] the root bending moment. With θ̇_d = 0 (a set-point) this is PHYSICS.md's
    law, and V = ½ I_h θ̇²/(1+g) + E_beam + ½ kp e²/(1+g) gives V̇ = −(kv + b_R)θ̇²/(1+g) − D_beam
    ≤ 0 for every g > −1 (the gain model refuses g ≤ −1; the loop is unstable for g < −1).
    The proof needs the true root moment. ``moment_source="modal_estimate"`` (default) takes
    M̂₀ from the estimator (Measurement.root_moment, reconstructed from the three gauges):
    the gauges hide mode 4 (they sit at the zeros of φ₄'') but mode 5 leaks into the 3-mode
    estimate, and on a 5-mode (or 10-, 20-mode) plant the continuous loop is unstable from
    g ≈ 1.65 — the default g = 1 is inside, with that margin. ``"gauge"`` uses the bending
    moment EI·2ε/h at one gauge (``gauge_index``) directly: away from the root it is not M₀,
    and with the paper's first gauge at 0.094 m the loop is unstable from g ≈ 6.2–6.5.

``variant="paper_integral"`` (the paper's (27) read consistently with (28)–(30); comparison only)
    τ = kp·(θ_d − θ) − kv·θ̇ − kf·σ·z,   σ = 2ε/h (curvature at the gauge [1/m]),   ż = θ̇·σ
    The storage function (28) makes it stable, but its linearisation about a set-point is plain
    PD (σ·z is second order), so it **adds no damping near the set-point**: the beam rings as
    under joint PD. ``kf`` [N m³/rad] weighs it.

Gains: kp [N·m/rad], kv [N·m·s/rad], g [-] (dimensionless: torque per N·m of root moment).
SI defaults kp = 3, kv = 1.2, g = 1 give the paper's Fig. 11: on the paper rig (5-mode truth,
4096-count encoder, 1 kHz) the 1.57 rad step settles (2 %) in 1.04 s with 0.07 % overshoot,
108 mm peak tip deflection and 4.7 N·m peak torque (kp·1.57, just under the 5 N·m limit).
"""

from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import Field, model_validator

from ..signals import Measurement, RefSample
from .base import Controller, Gains, TransferOffset, register

__all__ = ["StrainFeedback", "StrainFeedbackGains"]


class StrainFeedbackGains(Gains):
    """Gains of the strain-feedback law (SI)."""

    kp: float = Field(3.0, ge=0.0, le=1000.0, description="hub angle gain [N m/rad]")
    kv: float = Field(1.2, ge=0.0, le=100.0, description="hub rate gain [N m s/rad]")
    g: float = Field(
        1.0,
        gt=-1.0,
        le=100.0,
        description="root-moment feedback gain [-]; stable for every g > -1 (linear variant)",
    )
    variant: Literal["linear", "paper_integral"] = Field(
        "linear",
        description="linear: tau = -kp e - kv de + g M0 (default, provably stable); "
        "paper_integral: the paper's (27), adds no damping near the set-point (comparison only)",
    )
    kf: float = Field(
        1.0, ge=0.0, le=1e4, description="paper_integral only: weight of sigma*z [N m^3/rad]"
    )
    moment_source: Literal["modal_estimate", "gauge"] = Field(
        "modal_estimate",
        description="linear only: M0 from the modal estimate, or EI*2*eps/h at one gauge",
    )
    gauge_index: int = Field(
        0, ge=0, le=15, description="gauge used by paper_integral and moment_source='gauge'"
    )

    @model_validator(mode="after")
    def _variant_consistent(self) -> StrainFeedbackGains:
        if self.variant == "paper_integral" and self.moment_source != "modal_estimate":
            raise ValueError("moment_source applies to the linear variant only")
        return self


@register
class StrainFeedback(Controller):
    name: ClassVar[str] = "strain_feedback"
    description: ClassVar[str] = (
        "PD on the hub plus root bending-moment feedback g*M0 (stable for g > -1); "
        "variant paper_integral is the paper's (27), no damping near the set-point"
    )
    Gains: ClassVar[type[Gains]] = StrainFeedbackGains

    def _apply_gains(self) -> None:
        g = self.gains
        assert isinstance(g, StrainFeedbackGains)
        n_gauges = len(self.model.params.gauge_positions)
        if g.gauge_index >= n_gauges:
            raise ValueError(f"gauge_index must be < {n_gauges} (the rig's gauges)")
        p = self.model.params
        self._kp, self._kv, self._g, self._kf = g.kp, g.kv, g.g, g.kf
        self._integral = g.variant == "paper_integral"
        self._use_gauge = g.moment_source == "gauge"
        self._j = g.gauge_index
        self._curv_per_strain = 2.0 / p.beam_thickness  # [1/m per unit strain]
        self._moment_per_strain = p.flexural_rigidity * self._curv_per_strain  # [N m]

    def reset(self) -> None:
        self._z = 0.0  # [rad/m] paper_integral state ∫θ̇σ dt
        self._offset = TransferOffset(self.dt)

    def law(self, m: Measurement, ref: RefSample) -> float:
        """The law without the transfer offset [N m]; does not advance any state."""
        if self._integral:
            sigma = self._curv_per_strain * float(m.strains[self._j])
            return (
                self._kp * (ref.value - m.hub_angle)
                - self._kv * m.hub_rate
                - self._kf * sigma * self._z
            )
        moment = (
            self._moment_per_strain * float(m.strains[self._j])
            if self._use_gauge
            else m.root_moment
        )
        return (
            self._kp * (ref.value - m.hub_angle)
            + self._kv * (ref.rate - m.hub_rate)
            + self._g * moment
        )

    def update(self, m: Measurement, ref: RefSample) -> float:
        """Torque [N m]. Real-time path."""
        tau = self.law(m, ref) + self._offset.next()
        if self._integral:
            sigma = self._curv_per_strain * float(m.strains[self._j])
            self._z += m.hub_rate * sigma * self.dt
        return tau

    def bumpless_from(self, m: Measurement, ref: RefSample, torque: float) -> None:
        """Start from ``torque`` and decay onto the law (time constant 0.2 s)."""
        self._z = 0.0
        self._offset.arm(torque - self.law(m, ref))
