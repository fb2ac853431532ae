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

The filter is ``observer.DelayObserver`` (shared with strain feedback and the passivity PID):
with the rig's transport delay ``delay_s`` it runs on the sampled plant with its delay line
and the regulator acts on the state predicted to the instant the torque lands.

Real-time path: the filter's correction, the prediction to the landing instant, the control
law, and the filter's prediction with the torque actually commanded (saturated at the rig's
limit, as the actuator does): four small matrix products, no allocation. It only uses
Measurement.hub_angle and Measurement.strains (and, for a bumpless start, the estimator's
rates). The integrator integrates over the measured interval between readings.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar, Literal

import numpy as np
import numpy.typing as npt
import scipy.linalg
from pydantic import Field

from ..model import FlexLinkModel
from ..plant import discretize
from ..signals import Measurement, RefSample
from .base import Controller, Gains, TransferOffset, register
from .linear import LinearForm, input_names, static_form
from .observer import DelayObserver, ObserverNoise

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
        "fusing encoder and gauges, predicted over the rig's transport delay"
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
        # --- Kalman filter (shared observer, with the rig's delay) ------------------------
        noise = ObserverNoise(
            torque_noise=g.torque_noise,
            modal_noise=g.modal_noise,
            encoder_noise=g.encoder_noise,
            strain_noise=g.strain_noise,
        )
        previous = getattr(self, "_observer", None)
        self._observer = DelayObserver(model, dt, self.delay_s, noise)
        self._observer.adopt_state(previous)  # a gain change keeps the running estimate
        self._n = n
        self._ns = ns
        self._n_meas = self._observer.n_meas
        self._jt = float(model.M[0, 0])
        self._br = p.hub_friction
        self._limit = p.torque_limit
        self._rate_idx = n + 1

    @property
    def _xy(self) -> FloatArray:
        """The filter's running buffer [x̄; y] (kept across gain changes)."""
        return self._observer.state.xy

    def reset(self) -> None:
        self._observer.reset()
        self._z = 0.0  # [rad s] integral of the angle error
        self._t_prev = math.nan
        self._offset = TransferOffset(self.dt)

    def _law(self, x: FloatArray, ref: RefSample) -> float:
        K = self._K
        e = float(K.dot(x)) - K[0] * ref.value - K[self._rate_idx] * ref.rate
        return -e - self._kz * self._z + self._jt * ref.accel + self._br * ref.rate

    @property
    def estimate(self) -> FloatArray:
        """The filter's current state estimate x̂ = (θ, q, θ̇, q̇) (a copy)."""
        return self._observer.estimate

    def update(self, m: Measurement, ref: RefSample) -> float:
        """Torque [N m], saturated at the rig's limit. Real-time path."""
        h = self._interval(m.t)
        obs = self._observer
        x = obs.correct(m)
        raw = self._law(obs.land(), ref) + self._offset.next(h)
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
            self._z += h * err
        obs.commit(tau)
        return tau

    def bumpless_from(self, m: Measurement, ref: RefSample, torque: float) -> None:
        """Take over from ``torque``: the filter starts from the measurement, mismatch decaying.

        x̄ is set from the encoder angle, the gauge-decoupled q and the estimator's rates; the
        integrator starts at zero; the difference between ``torque`` and the law is a transfer
        offset decaying with 0.2 s (loading it into a slow integrator would hold it for
        seconds).
        """
        obs = self._observer
        obs.reset()
        obs.prime(m, rates=True, torque=torque)
        self._z = 0.0
        obs.correct(m)  # update() corrects this same reading again, to the same ŝ
        self._offset.arm(torque - self._law(obs.land(), ref))

    def linear_form(self, estimator: Any = None) -> LinearForm:
        """(θ, ε…, θ_d) → τ: the filter, the regulator on the landing state and (with
        q_integral > 0) the integrator z⁺ = z + dt·(θ̂ − θ_d) inside its zone."""
        n_g = len(self.model.params.gauge_positions)
        inputs = input_names(n_g)
        obs = self._observer
        ns = self._ns
        row = np.zeros(ns + 1)  # over (ŝ_land, θ_d)
        row[:ns] = -self._K
        row[ns] = self._K[0]
        names = obs.linear_form(inputs).outputs
        form = obs.closed_law_form(static_form(row, names, ("torque",)), inputs)
        if not self._has_int:
            return form
        # Add z: τ += −kz z;  z⁺ = z + dt·(θ̂[k|k] − θ_d), θ̂ = e₀·((I−LC)x̄ + L y).
        b = obs.linear_blocks()
        nz = form.n_states
        theta_x = b["IminusLC"][0]  # over x̄, the first ns filter states
        theta_y = b["L"][0]
        A = np.zeros((nz + 1, nz + 1))
        B = np.zeros((nz + 1, form.B.shape[1]))
        A[:nz, :nz] = form.A
        B[:nz] = form.B
        A[nz, :ns] = self.dt * theta_x
        A[nz, nz] = 1.0
        B[nz, : theta_y.size] = self.dt * theta_y
        B[nz, -1] = -self.dt
        C = np.hstack([form.C, [[-self._kz]]])
        # the torque also feeds the filter's prediction: the τ column of the filter's input
        tau_in = np.zeros(nz + 1)
        bl = obs.linear_form(inputs)
        tau_in[:nz] = bl.B[:, -1]
        A[:, nz] += tau_in * -self._kz
        return LinearForm(A, B, C, form.D, inputs)


def lqr_closed_loop(controller: LQR, truth: FlexLinkModel | None = None) -> ComplexArray:
    """Eigenvalues of the discrete closed loop: plant, Kalman filter, regulator, integrator.

    The plant is ``truth`` (default: the controller's own design model) sampled at the
    controller's dt with its delay; the filter sees the truth's hub angle and strains at the
    same gauges, so a bigger truth model shows spill-over of the unmodelled modes. Every
    |λ| < 1 means the linear loop (without saturation) is stable. (``controlcore.margins``
    gives the margins of every controller the same way.)
    """
    from ..margins import closed_loop

    plant = controller.model if truth is None else truth
    form = controller.linear_form()
    return closed_loop(plant, form, controller.dt, controller.delay_s).eigenvalues()
