"""``joint_pd``: the rigid-body baseline, a PD loop on the hub angle.

    τ = kp·(θ_d − θ) + kd·(θ̇_d − θ̇)

θ from the encoder, θ̇ the estimator's filtered derivative, θ_d and θ̇_d the reference's value
[rad] and rate [rad/s]. It ignores the beam: the tip then rings at the closed-loop flexible
frequency, which is what the other laws are compared against. The defaults (kp = 1.5 N·m/rad,
kd = 0.6 N·m·s/rad) give about the same rigid-body bandwidth as the passivity PID's SI gains.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np
from pydantic import Field

from ..signals import Measurement, RefSample
from .base import Controller, Gains, TransferOffset, register
from .linear import LinearForm, series, static_form

__all__ = ["JointPD", "JointPDGains"]


class JointPDGains(Gains):
    """Gains of the hub-angle PD."""

    kp: float = Field(1.5, ge=0.0, le=1000.0, description="proportional gain [N m/rad]")
    kd: float = Field(0.6, ge=0.0, le=100.0, description="derivative gain [N m s/rad]")


@register
class JointPD(Controller):
    name: ClassVar[str] = "joint_pd"
    description: ClassVar[str] = "PD on the hub angle (rigid-body baseline; ignores the beam)"
    Gains: ClassVar[type[Gains]] = JointPDGains

    def _apply_gains(self) -> None:
        g = self.gains
        assert isinstance(g, JointPDGains)
        self._kp = g.kp
        self._kd = g.kd

    def reset(self) -> None:
        self._t_prev = math.nan
        self._offset = TransferOffset(self.dt)

    def law(self, m: Measurement, ref: RefSample) -> float:
        """The PD law without the transfer offset [N m]."""
        return self._kp * (ref.value - m.hub_angle) + self._kd * (ref.rate - m.hub_rate)

    def update(self, m: Measurement, ref: RefSample) -> float:
        """Torque [N m]. Real-time path."""
        return self.law(m, ref) + self._offset.next(self._interval(m.t))

    def bumpless_from(self, m: Measurement, ref: RefSample, torque: float) -> None:
        """Start from ``torque`` and decay onto the PD law (time constant 0.2 s)."""
        self._offset.arm(torque - self.law(m, ref))

    def linear_form(self, estimator: Any = None) -> LinearForm:
        """(θ, ε…, θ_d) → τ: the estimator's Tustin rate and the PD law."""
        est = self._estimator(estimator)
        outs = est.linear_outputs()
        law = np.zeros(len(outs) + 1)
        law[outs.index("hub_angle")] = -self._kp
        law[outs.index("hub_rate")] = -self._kd
        law[-1] = self._kp
        return series(
            est.linear_form(), static_form(law, (*outs, "reference"), ("torque",)), passthrough=1
        )
