"""``lqr``: discrete LQR on the n-mode model with a steady-state Kalman filter.

Design (in ``_apply_gains``, not on the real-time path), on the controller's model (3 modes by
default, so a bigger truth's higher modes are honest spill-over):

- plant: ZOH discretisation (Φ, Γ) of ṡ = A s + B τ at the controller's dt, s = (θ, q, θ̇, q̇);
- cost Σ (s−s_d)ᵀQ(s−s_d) + q_integral·z² + r·τ², Q = q_theta·cᵀc + diag(0, q_modes·1ₙ,
  q_rates, q_rates·1ₙ) in SI units of the state (rad, m, rad/s, m/s), c the hub angle (or,
  with ``angle_output="tip"``, the tip angle θ + w(L)/(R+L)); r in 1/(N·m)²; the gain comes
  from ``scipy.linalg.solve_discrete_are``;
- reference feed-forward: the regulated state is s − s_d with s_d = (θ_d, 0, θ̇_d, 0) and
  τ_ff = J_t·θ̈_d + b_R·θ̇_d (the rigid-body inverse), so a step has zero steady-state error
  without an integrator (the rigid mode has no spring);
- optional integral action (``q_integral > 0``; off by default): z[k+1] = z[k] + dt·(θ̂ − θ_d)
  [rad·s] removes the offset of a torque bias, Coulomb friction or a gauge offset. It is
  integrated only while |θ̂ − θ_d| < ``integral_zone`` and not deeper into saturation, since
  the long rise of a 1.57 rad step would otherwise wind it up (q_integral = 20: 28 % overshoot
  without the zone, 3 % with it);
- Kalman filter (steady state, from the dual DARE) fusing the encoder angle and the gauge
  strains, measurement model C = [output_matrix("hub_angle"); output_matrix("strain")], with
  measurement noise σ_θ (default one encoder count/√12) and σ_ε per gauge, and process noise
  from an input-torque disturbance σ_τ plus a modal-velocity noise σ_q̇. σ_ε = 1e-5 is far
  above the ADC's resolution (2e-7) on purpose: it stands for the unmodelled modes. With
  σ_ε = 2e-7 the filter trusts the gauges so much that mode 5 (147 Hz, seen by the gauges)
  destabilises the loop on a 5-mode plant (``lqr_closed_loop`` shows |λ| = 1.022).

Defaults q_theta = 8, q_modes = 1e3, q_rates = 0.4, r = 1 (K_θ ≈ 2.3 N·m/rad): on the paper rig
(5-mode truth, 1 kHz, 4096-count encoder) a 1.57 rad step settles (2 %) in 0.95 s with 0.9 %
overshoot and 100 mm peak tip deflection, against 1.04 s and 112 mm for the default joint PD.

Real-time path: the filter's correction x̂ = [I − LC | L]·[x̄; y], the control law, and the
prediction x̄⁺ = [Φ | Γ]·[x̂; τ] with the torque actually commanded (saturated at the rig's
limit, as the actuator does): three small matrix products, no allocation. It only uses
Measurement.hub_angle and Measurement.strains (and, for a bumpless start, the estimator's
rates).
"""

from __future__ import annotations

import math
from typing import ClassVar, Literal

import numpy as np
import numpy.typing as npt
import scipy.linalg
from pydantic import Field

from ..model import FlexLinkModel
from ..plant import discretize
from ..signals import Measurement, RefSample
from .base import Controller, Gains, TransferOffset, register

__all__ = ["LQR", "LQRGains", "lqr_closed_loop"]

FloatArray = npt.NDArray[np.float64]
ComplexArray = npt.NDArray[np.complex128]


class LQRGains(Gains):
    """Weights and noise levels of the LQR + Kalman design (SI)."""

    q_theta: float = Field(8.0, gt=0.0, le=1e9, description="weight on angle error [1/rad^2]")
    angle_output: Literal["hub", "tip"] = Field(
        "hub", description="angle weighted by q_theta: hub angle or tip angle (θ + w(L)/(R+L))"
    )
    q_modes: float = Field(1e3, ge=0.0, le=1e12, description="weight on modal coordinates [1/m^2]")
    q_rates: float = Field(
        0.4, ge=0.0, le=1e9, description="weight on hub and modal rates [s^2/rad^2, s^2/m^2]"
    )
    q_integral: float = Field(
        0.0,
        ge=0.0,
        le=1e9,
        description="weight on the angle-error integral (0: no integrator) [1/(rad s)^2]",
    )
    integral_zone: float = Field(
        0.2,
        gt=0.0,
        le=10.0,
        description="the integrator only runs while |theta - theta_d| is below this [rad]",
    )
    r: float = Field(1.0, gt=0.0, le=1e9, description="weight on torque [1/(N m)^2]")
    torque_noise: float = Field(
        0.05, gt=0.0, le=100.0, description="process noise: input torque disturbance [N m]"
    )
    modal_noise: float = Field(
        1e-3, ge=0.0, le=10.0, description="process noise on modal rates per step [m/s]"
    )
    encoder_noise: float | None = Field(
        None, gt=0.0, le=1.0, description="encoder noise [rad] (None: one count/sqrt(12))"
    )
    strain_noise: float = Field(
        1e-5,
        gt=0.0,
        le=1e-2,
        description="gauge strain noise [-] per gauge; stands for unmodelled modes, not the ADC",
    )


def _dlqr(Phi: FloatArray, Gam: FloatArray, Q: FloatArray, R: FloatArray) -> FloatArray:
    P = scipy.linalg.solve_discrete_are(Phi, Gam, Q, R)
    return np.linalg.solve(R + Gam.T @ P @ Gam, Gam.T @ P @ Phi)


@register
class LQR(Controller):
    name: ClassVar[str] = "lqr"
    description: ClassVar[str] = (
        "discrete LQR on the modal model with integral action and a Kalman filter "
        "fusing encoder and gauges"
    )
    Gains: ClassVar[type[Gains]] = LQRGains

    def _apply_gains(self) -> None:
        g = self.gains
        assert isinstance(g, LQRGains)
        model, dt = self.model, self.dt
        p = model.params
        n = model.n_modes
        ns = model.n_states
        Phi, Gam = discretize(model.A, model.B, dt)
        # --- regulator ------------------------------------------------------------------
        q = np.concatenate([[0.0], np.full(n, g.q_modes), [g.q_rates], np.full(n, g.q_rates)])
        c_angle = model.output_matrix("tip_angle" if g.angle_output == "tip" else "hub_angle")
        Q = np.diag(q) + g.q_theta * (c_angle.T @ c_angle)
        self._has_int = g.q_integral > 0
        self._zone = g.integral_zone
        if self._has_int:
            Pa = np.zeros((ns + 1, ns + 1))
            Pa[:ns, :ns] = Phi
            Pa[ns, 0] = dt
            Pa[ns, ns] = 1.0
            Ga = np.vstack([Gam, [[0.0]]])
            Qa = np.zeros((ns + 1, ns + 1))
            Qa[:ns, :ns] = Q
            Qa[ns, ns] = g.q_integral
            K = _dlqr(Pa, Ga, Qa, np.array([[g.r]]))
            self._K = K[0, :ns].copy()
            self._kz = float(K[0, ns])
        else:
            K = _dlqr(Phi, Gam, Q, np.array([[g.r]]))
            self._K = K[0].copy()
            self._kz = 0.0
        # --- Kalman filter --------------------------------------------------------------
        C = np.vstack([model.output_matrix("hub_angle"), model.output_matrix("strain")])
        n_meas = C.shape[0]
        enc = (
            g.encoder_noise if g.encoder_noise is not None else p.encoder_resolution / math.sqrt(12)
        )
        Rn = np.diag([enc**2] + [g.strain_noise**2] * (n_meas - 1))
        Qn = g.torque_noise**2 * (Gam @ Gam.T)
        Qn[n + 2 :, n + 2 :] += np.eye(n) * g.modal_noise**2
        Qn += np.eye(ns) * 1e-16  # keeps the DARE well posed when noises are tiny
        Pf = scipy.linalg.solve_discrete_are(Phi.T, C.T, Qn, Rn)
        self._L = Pf @ C.T @ np.linalg.inv(C @ Pf @ C.T + Rn)
        self._Phi, self._gam = Phi, Gam[:, 0].copy()
        self._C = C
        self._IminusLC = np.eye(ns) - self._L @ C
        self._n = n
        self._ns = ns
        self._n_meas = n_meas
        self._jt = float(model.M[0, 0])
        self._br = p.hub_friction
        self._limit = p.torque_limit
        self._strain_pinv = np.linalg.pinv(C[1:, 1 : n + 1])  # q from strains, for priming
        self._rate_idx = n + 1
        # Real-time products in one call each: x̂ = [I−LC | L]·[x̄; y], x̄⁺ = [Φ | γ]·[x̂; τ].
        self._corr_mat = np.hstack([self._IminusLC, self._L])
        self._pred_mat = np.hstack([Phi, Gam])

    def reset(self) -> None:
        ns = self._ns
        self._xy = np.zeros(ns + self._n_meas)  # [x̄[k|k−1]; y[k]]
        self._xbar = self._xy[:ns]  # predicted state (a view)
        self._y = self._xy[ns:]  # measurement (a view)
        self._xt = np.zeros(ns + 1)  # [x̂[k|k]; τ[k]]
        self._xhat = self._xt[:ns]  # corrected state (a view)
        self._z = 0.0  # [rad s] integral of the angle error
        self._primed = False
        self._offset = TransferOffset(self.dt)

    def _prime(self, m: Measurement) -> None:
        """Start the filter at the measured angle and gauge-decoupled q, at rest."""
        n = self._n
        self._xbar[:] = 0.0
        self._xbar[0] = m.hub_angle
        strains = np.asarray(m.strains, dtype=float)[: self._n_meas - 1]
        self._xbar[1 : n + 1] = self._strain_pinv @ strains
        self._primed = True

    def _correct(self, m: Measurement) -> FloatArray:
        y = self._y
        y[0] = m.hub_angle
        y[1:] = m.strains[: self._n_meas - 1]
        np.dot(self._corr_mat, self._xy, out=self._xhat)
        return self._xhat

    def _law(self, x: FloatArray, ref: RefSample) -> float:
        K = self._K
        e = float(K.dot(x)) - K[0] * ref.value - K[self._rate_idx] * ref.rate
        return -e - self._kz * self._z + self._jt * ref.accel + self._br * ref.rate

    @property
    def estimate(self) -> FloatArray:
        """The filter's current state estimate x̂ = (θ, q, θ̇, q̇) (a copy)."""
        return self._xhat.copy()

    def update(self, m: Measurement, ref: RefSample) -> float:
        """Torque [N m], saturated at the rig's limit. Real-time path."""
        if not self._primed:
            self._prime(m)
        x = self._correct(m)
        raw = self._law(x, ref) + self._offset.next()
        lim = self._limit
        tau = lim if raw > lim else (-lim if raw < -lim else raw)
        err = x[0] - ref.value
        if (
            self._has_int
            and -self._zone < err < self._zone
            and (tau == raw or (err > 0) == (raw > 0))
        ):
            # Conditional integration: only near the set-point (a step's long rise would wind
            # the integrator up) and never deeper into saturation.
            self._z += self.dt * err
        self._xt[-1] = tau
        np.dot(self._pred_mat, self._xt, out=self._xbar)
        return tau

    def bumpless_from(self, m: Measurement, ref: RefSample, torque: float) -> None:
        """Take over from ``torque``: the filter starts from the measurement, mismatch decaying.

        x̄ is set from the encoder angle, the gauge-decoupled q and the estimator's rates; the
        integrator starts at zero; the difference between ``torque`` and the law is a transfer
        offset decaying with 0.2 s (loading it into a slow integrator would hold it for
        seconds).
        """
        n = self._n
        self._prime(m)
        self._xbar[n + 1] = m.hub_rate
        self._xbar[n + 2 :] = np.asarray(m.modal_rate, dtype=float)[:n]
        self._z = 0.0
        # What update() will compute from this x̄ and the same measurement.
        y = np.concatenate([[m.hub_angle], np.asarray(m.strains, dtype=float)[: self._n_meas - 1]])
        x = self._IminusLC @ self._xbar + self._L @ y
        self._offset.arm(torque - self._law(x, ref))


def lqr_closed_loop(controller: LQR, truth: FlexLinkModel | None = None) -> ComplexArray:
    """Eigenvalues of the discrete closed loop: plant, Kalman filter, regulator, integrator.

    The plant is ``truth`` (default: the controller's own design model) discretised at the
    controller's dt; the filter sees the truth's hub angle and strains at the same gauges, so
    a bigger truth model shows spill-over of the unmodelled modes. States (s, x̄, z). Every
    |λ| < 1 means the linear loop (without saturation) is stable.
    """
    c = controller
    plant = c.model if truth is None else truth
    ns = c._ns
    Phi_t, Gam_t = discretize(plant.A, plant.B, c.dt)
    gam_t = Gam_t[:, 0]
    nt = plant.n_states
    C_t = np.vstack([plant.output_matrix("hub_angle"), plant.output_matrix("strain")])
    if C_t.shape[0] != c._n_meas:
        raise ValueError("the truth model must have the same gauges as the design model")
    # x̂ = (I − LC) x̄ + L C_t s ;  τ = −K x̂ − kz z ;  s⁺ = Φ_t s + γ_t τ ;
    # x̄⁺ = Φ x̂ + γ τ ;  z⁺ = z + dt·x̂₀
    M_hat = np.hstack([c._L @ C_t, c._IminusLC, np.zeros((ns, 1))])
    tau_row = -c._K @ M_hat
    tau_row[-1] -= c._kz
    top = np.hstack([Phi_t, np.zeros((nt, ns + 1))]) + np.outer(gam_t, tau_row)
    mid = c._Phi @ M_hat + np.outer(c._gam, tau_row)
    bottom = c.dt * M_hat[:1]
    bottom[0, -1] += 1.0
    Acl = np.vstack([top, mid, bottom])
    if not c._has_int:
        Acl = Acl[:-1, :-1]
    return np.linalg.eigvals(Acl)
