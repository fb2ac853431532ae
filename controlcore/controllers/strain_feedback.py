"""``strain_feedback``: PD on the hub plus feedback of the beam's root bending moment.

Two variants (PHYSICS.md §6; the paper's (27) is garbled as printed):

``variant="linear"`` (default)
    τ = kp·(θ_d − θ) + kv·(θ̇_d − θ̇) + g·M̂₀
    with M̂₀ [N m] the root bending moment. For the continuous loop with the true root moment,
    V = ½ I_h θ̇²/(1+g) + E_beam + ½ kp e²/(1+g) gives V̇ = −(kv + b_R)θ̇²/(1+g) − D_beam ≤ 0
    for every g > −1. That claim does not carry over to the loop that runs (sampled, 3-gauge
    estimate, 5-mode plant): there g = −0.9 grows and g = 2 is stable. The gain bounds
    ``G_MIN``, ``G_MAX`` come from ``controlcore.margins`` (see ``G_HELP``).
    ``moment_source="modal_estimate"`` (default) takes M̂₀ from the modal estimate;
    ``"gauge"`` uses the bending moment EI·2ε/h at one gauge (``gauge_index``) instead: away
    from the root it is not M₀.

``variant="paper_integral"`` (the paper's (27) read consistently with (28)–(30); comparison only)
    τ = kp·(θ_d − θ) − kv·θ̇ − kf·σ·z,   σ = 2ε/h (curvature at the gauge [1/m]),   ż = θ̇·σ
    The storage function (28) makes it stable, but its linearisation about a set-point is plain
    PD (σ·z is second order), so it **adds no damping near the set-point**: the beam rings as
    under joint PD. ``kf`` [N m³/rad] weighs it.

What the law is fed (``estimate``):

``"observer"`` (default)
    θ, θ̇ and M₀ from a steady-state Kalman filter on the 3-mode sampled model fusing the
    encoder and the gauges (``observer.DelayObserver``), predicted over the rig's transport
    delay ``delay_s`` to the instant this cycle's torque lands. Design torque noise 0.005 N·m:
    slow enough that encoder quantisation and modes 4–5 barely reach the torque (the widest
    delay and gain margins of the values tried: 0.005, 0.02, 0.05, 0.2).
``"filtered"`` (preset ``"paper"``)
    the estimator's Tustin derivative of the encoder (300 rad/s) and its 3-gauge M̂₀: the
    paper's loop. It needs a delay-free rig: unstable from about 0.3 ms of transport delay
    (mode 4 near 90 Hz, ζ = 0.001, through the kv rate loop), and at rest the differentiated
    encoder quantisation puts ≈ 0.26 N·m rms of torque chatter on it.

Gains: kp [N·m/rad], kv [N·m·s/rad], g [-]. SI defaults kp = 3, kv = 1.2, g = 1 (the paper's
Fig. 11 in SI). Measured on the sim rig (5-mode plant, 4096-count encoder, 5 mV rms gauge noise,
1 kHz), 1.57 rad step, settling (2 %) of the true tip angle:

=========== ========== ====================== ===================================
estimate    delay      settling               torque rms after 3 s / saturated
=========== ========== ====================== ===================================
observer    0, 1, 2 ms 1.016 / 1.017 / 1.018 s 0.016 N·m / none
filtered    0 ms       1.04 s                 0.26 N·m / none
filtered    1 ms       limit cycle            4.2 N·m / 54 % (the supervisor faults it)
=========== ========== ====================== ===================================

Margins (``controlcore.margins``, designed for the rig's delay d): observer tolerates up to
4.8 / 5.8 / 6.9 ms total delay for d = 0 / 1 / 2 ms, gain margin 2.6 / 2.5 / 2.4; filtered
tolerates 0.31 ms.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar, Literal

import numpy as np
from pydantic import Field, model_validator

from ..signals import Measurement, RefSample
from .base import Controller, Gains, TransferOffset, register
from .linear import LinearForm, input_names, series, static_form
from .observer import ObserverGains, build_observer

__all__ = ["StrainFeedback", "StrainFeedbackGains", "PRESETS", "G_HELP", "G_MIN", "G_MAX"]

#: Named gain sets. "paper": the paper's SI gains on the delay-free loop (PHYSICS.md §6),
#: for comparison; "robust": the defaults, which survive the rig's delay.
PRESETS: dict[str, dict[str, Any]] = {
    "robust": {},
    "paper": {"kp": 3.0, "kv": 1.2, "g": 1.0, "estimate": "filtered"},
}

#: Stable range of g, from the sampled-loop analysis (``controlcore.margins``), not from the
#: continuous proof (which needs the true M₀ and no sampling).
G_MIN, G_MAX = -0.35, 3.5
G_HELP = (
    "root-moment feedback gain [-]. Bounds from the sampled-loop analysis (controlcore.margins: "
    "5-mode plant, 3-gauge estimate, 1 kHz, kp 3, kv 1.2), not from the continuous g > -1 "
    "proof, which does not hold here: filtered estimate stable for -0.4 < g < 3.55 at 0 ms "
    "(g = -0.9 grows, |lambda| = 1.0008; g = 2 is stable); observer stable for -1 < g < 5.1 at "
    "1 ms and g < 3.8 at 2 ms. The allowed range is the one stable in all of these; other kp, "
    "kv or delays: read the margins"
)


class StrainFeedbackGains(ObserverGains):
    """Gains of the strain-feedback law (SI)."""

    kp: float = Field(3.0, ge=0.0, le=1000.0, description="hub angle gain [N m/rad]")
    kv: float = Field(1.2, ge=0.0, le=100.0, description="hub rate gain [N m s/rad]")
    g: float = Field(
        1.0,
        ge=G_MIN,
        le=G_MAX,
        description=G_HELP,
    )
    variant: Literal["linear", "paper_integral"] = Field(
        "linear",
        description="linear: tau = -kp e - kv de + g M0 (default); "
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
        "PD on the hub plus root bending-moment feedback g*M0, fed by a Kalman observer "
        "predicted over the rig's delay; preset 'paper' is the paper's delay-free loop; "
        "variant paper_integral is the paper's (27), no damping near the set-point"
    )
    Gains: ClassVar[type[Gains]] = StrainFeedbackGains
    PRESETS: ClassVar[dict[str, dict[str, Any]]] = PRESETS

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
        self._limit = p.torque_limit
        self._observer = build_observer(self, g)
        if self._observer is not None:
            model = self.model
            n = model.n_modes
            # M̂₀ from the predicted state: the root moment, or the moment at one gauge.
            if self._use_gauge:
                mrow = self._moment_per_strain * model.output_matrix("strain")[self._j]
            else:
                mrow = model.output_matrix("root_moment")[0]
            self._mrow = np.ascontiguousarray(mrow)
            self._rate_i = n + 1

    def reset(self) -> None:
        self._z = 0.0  # [rad/m] paper_integral state ∫θ̇σ dt
        self._t_prev = math.nan
        self._offset = TransferOffset(self.dt)
        if self._observer is not None:
            self._observer.reset()

    def _fed(self, m: Measurement) -> tuple[float, float, float]:
        """(θ, θ̇, M₀) the law acts on: predicted to the landing instant, or as measured."""
        obs = self._observer
        if obs is None:
            moment = (
                self._moment_per_strain * float(m.strains[self._j])
                if self._use_gauge
                else m.root_moment
            )
            return m.hub_angle, m.hub_rate, moment
        s = obs.land()
        return float(s[0]), float(s[self._rate_i]), float(self._mrow.dot(s))

    def law(self, m: Measurement, ref: RefSample) -> float:
        """The law without the transfer offset [N m]; does not advance any state.

        With the observer, call after the observer's correction for this reading.
        """
        theta, rate, moment = self._fed(m)
        if self._integral:
            sigma = self._curv_per_strain * float(m.strains[self._j])
            return self._kp * (ref.value - theta) - self._kv * rate - self._kf * sigma * self._z
        return self._kp * (ref.value - theta) + self._kv * (ref.rate - rate) + self._g * moment

    def update(self, m: Measurement, ref: RefSample) -> float:
        """Torque [N m]. Real-time path."""
        obs = self._observer
        h = self._interval(m.t)
        if obs is not None:
            obs.correct(m)
        tau = self.law(m, ref) + self._offset.next(h)
        if self._integral:
            sigma = self._curv_per_strain * float(m.strains[self._j])
            self._z += m.hub_rate * sigma * h
        if obs is not None:
            lim = self._limit
            tau = lim if tau > lim else (-lim if tau < -lim else tau)
            obs.commit(tau)
        return tau

    def bumpless_from(self, m: Measurement, ref: RefSample, torque: float) -> None:
        """Start from ``torque`` and decay onto the law (time constant 0.2 s)."""
        self._z = 0.0
        obs = self._observer
        if obs is not None:
            obs.reset()
            obs.prime(m, rates=True, torque=torque)
            obs.correct(m)  # update() corrects this same reading again, to the same ŝ
        self._offset.arm(torque - self.law(m, ref))

    def linear_form(self, estimator: Any = None) -> LinearForm:
        """(θ, ε…, θ_d) → τ about a set-point (paper_integral: its linearisation, PD)."""
        n_g = len(self.model.params.gauge_positions)
        inputs = input_names(n_g)
        g = 0.0 if self._integral else self._g
        obs = self._observer
        if obs is not None:
            row = np.zeros(self.model.n_states + 1)  # over (ŝ_land, θ_d)
            row[0] = -self._kp
            row[self._rate_i] = -self._kv
            row[:-1] += g * self._mrow
            row[-1] = self._kp
            names = obs.linear_form(inputs).outputs
            return obs.closed_law_form(static_form(row, names, ("torque",)), inputs)
        est = self._estimator(estimator)
        outs = est.linear_outputs()
        law = np.zeros(len(outs) + 1)  # over (measurement outputs, θ_d)
        law[outs.index("hub_angle")] = -self._kp
        law[outs.index("hub_rate")] = -self._kv
        if self._use_gauge:
            law[outs.index(f"strain_{self._j}")] = g * self._moment_per_strain
        else:
            law[outs.index("root_moment")] = g
        law[-1] = self._kp
        return series(
            est.linear_form(), static_form(law, (*outs, "reference"), ("torque",)), passthrough=1
        )
