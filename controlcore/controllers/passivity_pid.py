"""``passivity_pid``: the paper's passivity-based PID on the negative-mode reflected output.

Output (the paper's (23) with φᵢ(L) = (−1)^{i+1}, PHYSICS.md §5), from the gauge estimate q̂:

    y_MIR = (R+L)·θ − Σᵢ kᵢ q̂ᵢ  [m],        ȳ = y_MIR/(R+L)  [rad]

τ → d/dt y_MIR is passive on the n-mode model for kᵢ > 0 (every residue positive; see
:func:`mir_rate_residues`). The controller works on ȳ, the controlled *tip-angle proxy*, so all
gains are per radian (for the paper's R = 0, L = 1 m the numbers equal those on y_MIR in m):

    τ = Kx·(θ̇_d − v) + kp·e + ∫ki·e dt + kd·(θ̇_d − v) + τ_ff,   e = θ_d − ȳ,   v = s/(s/ωf+1)·ȳ

- inner passive compensator C(s) = Kx·s/(s/ωf + 1) (the paper's (25)), discretised with Tustin
  (v above): a rolled-off rate feedback of ȳ with Kx [N·m·s/rad]; ωf [rad/s] must roll off
  below the first unmodelled mode and, with gauges, below ≈ 219 Hz where spill-over breaks
  passivity. ``rate_feedforward`` (default on) also feeds the reference's analytic rate θ̇_d
  through it: exogenous, so passivity is untouched, and without it the compensator's damping
  drags a tracked sine ≈ 40° behind (measured at the paper's 2 rad/s);
- outer PID on the tip-angle error: the reference θ_d [rad] is the desired *tip* angle; the
  derivative acts on the compensator's filtered rate v (no derivative kick) and the reference's
  analytic rate; kd defaults to 0 because the inner loop already damps;
- anti-windup against the rig's torque limit: ``back_calculation`` (while saturated the
  integrator is unwound by (τ_sat − τ)/T_t, T_t = ``tracking_time_s``, towards zero but never
  past it, so a saturating feed-forward kick cannot wind it the other way) or ``clamp``
  (conditional integration); the output is saturated at the limit so the integrator knows what
  was applied;
- acceleration feed-forward τ_ff = α·J_t·a_f, α [-] scaling the rigid inertia
  J_t = I_h + ρA L³/3. **Reading of α, β chosen here:** the paper's "two first-order filters"
  are 1/(βs + 1) each, β a time constant [s]. With ``feedforward="filtered_reference"`` (the
  default, PHYSICS.md §5's reading) they act on the reference *value*:
  τ_ff = J_t·α·(s/(βs+1))²·θ_d — the acceleration of the reference smoothed twice, which gives a
  usable push-then-brake even for a step (whose analytic acceleration is an impulse). With
  ``feedforward="reference_accel"`` they filter the reference's analytic acceleration
  RefSample.accel: τ_ff = J_t·α·θ̈_d/(βs+1)², exact for smooth references with β = 0 and zero
  for steps. The filter is discretised exactly (ZOH) and primed at the measured ȳ, so a step
  from rest gets its feed-forward kick but a reset does not. Trade-off, measured: the paper's
  β = 0.5 s suits steps (a small, slow kick) but lags 2·atan(ωβ) = 90° at 2 rad/s, so for the
  paper's sine tracking use ``reference_accel`` with β = 0 (weights 3: max error 0.021 rad,
  lag 0.9°, against 0.077 rad and 28 % too much amplitude with the default β = 0.5 s); for
  steps, β < 0.2 s saturates the actuator (J_t·1.57/β² > 5 N·m).

SI gains (PHYSICS.md §5; the paper's own are in rig units, about six times too weak as SI):
kp = 1.5 N·m/rad, Kx = 0.6 N·m·s/rad, ki = 0.06 N·m/(rad·s), kᵢ = 1, ωf = 400 rad/s, α = 1,
β = 0.5 s. On the paper rig (5-mode truth, 3-gauge estimate, 4096-count encoder, 1 kHz) they
take a 1.57 rad step to within 2 % in 0.80 s (rise 0.46 s, overshoot 1.4 %) with 92 mm peak tip
deflection and 2.8 N·m peak torque. The integrator is slow (ki/kp = 0.04 1/s): the 1.4 %
overshoot it leaves decays over tens of seconds, inside the 2 % band.

Bumpless transfer: see :meth:`PassivityPID.bumpless_from` (filters primed on the measurement,
the remaining difference a decaying transfer offset).
"""

from __future__ import annotations

import math
from typing import ClassVar, Literal

import numpy as np
import numpy.typing as npt
import scipy.linalg
from pydantic import Field

from ..model import FlexLinkModel
from ..signals import Measurement, RefSample
from .base import Controller, Gains, TransferOffset, register

__all__ = ["PassivityPID", "PassivityPIDGains", "mir_rate_residues"]

FloatArray = npt.NDArray[np.float64]
ComplexArray = npt.NDArray[np.complex128]


class PassivityPIDGains(Gains):
    """Gains of the passivity-based PID (SI, per radian of the tip-angle proxy)."""

    kp: float = Field(1.5, ge=0.0, le=1000.0, description="proportional gain [N m/rad]")
    ki: float = Field(0.06, ge=0.0, le=1000.0, description="integral gain [N m/(rad s)]")
    kd: float = Field(0.0, ge=0.0, le=100.0, description="derivative gain [N m s/rad]")
    Kx: float = Field(
        0.6,
        ge=0.0,
        le=100.0,
        description="passive compensator gain Kx of Kx s/(s/wf+1) [N m s/rad]",
    )
    wf: float = Field(400.0, gt=0.0, le=1e4, description="compensator roll-off wf [rad/s]")
    modal_weights: tuple[float, ...] = Field(
        (1.0, 1.0, 1.0),
        min_length=1,
        max_length=20,
        description="modal weights k_i > 0 of y_MIR = (R+L) theta - sum k_i q_i [-]",
    )
    alpha: float = Field(1.0, ge=0.0, le=10.0, description="feed-forward scale on J_t [-]")
    beta: float = Field(
        0.5, ge=0.0, le=10.0, description="time constant of each feed-forward filter [s]"
    )
    feedforward: Literal["filtered_reference", "reference_accel"] = Field(
        "filtered_reference",
        description="filtered_reference: J_t alpha (s/(beta s+1))^2 theta_d; "
        "reference_accel: J_t alpha accel_d/(beta s+1)^2",
    )
    rate_feedforward: bool = Field(
        True,
        description="feed the reference rate through the compensator: Kx*(rate_d - dy/dt) "
        "instead of -Kx*dy/dt (tracking without the compensator's lag; no effect on steps)",
    )
    anti_windup: Literal["back_calculation", "clamp"] = Field(
        "back_calculation", description="integrator anti-windup against the torque limit"
    )
    tracking_time_s: float = Field(
        0.1, gt=0.0, le=100.0, description="back-calculation tracking time constant [s]"
    )
    integral_zone: float = Field(
        10.0,
        gt=0.0,
        le=10.0,
        description="integrate the tip-angle error only while |e| < this [rad]; the default "
        "(10) integrates always. Measured on a 1.57 rad step: 1.0 settles in 0.87 s with 0.7 % "
        "overshoot, 0.1 removes the slow creep but settles in 1.8 s",
    )


def mir_rate_residues(
    model: FlexLinkModel, modal_weights: npt.ArrayLike
) -> tuple[ComplexArray, ComplexArray]:
    """Poles and residues of τ → d/dt y_MIR on the model's state space.

    G(s) = C (sI − A)⁻¹ B with C the y_MIR row on the velocities; with A = V Λ V⁻¹ the residue
    at pole λᵢ is (C V)ᵢ (V⁻¹ B)ᵢ. A pair c·s/(s² + ω²) has residue c/2 at s = jω, so passivity
    of the lightly damped model shows as residues with positive real part (and a small
    imaginary part from damping). Poles are returned with Im ≥ 0, sorted by |λ|.
    """
    n1 = model.n_modes + 1
    C = np.zeros(model.n_states)
    C[n1:] = model.mir_row(modal_weights)
    lam, V = np.linalg.eig(model.A)
    left = np.linalg.solve(V, model.B[:, 0])
    res = (C @ V) * left
    keep = lam.imag >= 0
    lam, res = lam[keep], res[keep]
    order = np.argsort(np.abs(lam))
    return lam[order], res[order]


@register
class PassivityPID(Controller):
    name: ClassVar[str] = "passivity_pid"
    description: ClassVar[str] = (
        "passive compensator Kx s/(s/wf+1) on the negative-mode reflected output y_MIR, "
        "outer PID on the tip-angle proxy with anti-windup and acceleration feed-forward"
    )
    Gains: ClassVar[type[Gains]] = PassivityPIDGains

    def _apply_gains(self) -> None:
        g = self.gains
        assert isinstance(g, PassivityPIDGains)
        p = self.model.params
        n_est = len(p.gauge_positions)
        if len(g.modal_weights) != n_est:
            raise ValueError(
                f"modal_weights must hold {n_est} weights (one per estimated mode), "
                f"got {len(g.modal_weights)}"
            )
        if any(k <= 0 for k in g.modal_weights):
            raise ValueError("modal_weights must be > 0 (passivity of tau -> d/dt y_MIR)")
        nyquist = math.pi / self.dt
        if g.wf >= nyquist:
            raise ValueError(f"wf must be below the Nyquist rate pi/dt = {nyquist:.4g} rad/s")
        self._arm = p.hub_radius + p.beam_length
        self._w = np.asarray(g.modal_weights, dtype=float) / self._arm
        # Tustin of s/(s/wf + 1): v[k] = a v[k-1] + b (y[k] - y[k-1]).
        tau_f = 1.0 / g.wf
        self._fa = (2.0 * tau_f - self.dt) / (2.0 * tau_f + self.dt)
        self._fb = 2.0 / (2.0 * tau_f + self.dt)
        self._kp, self._ki, self._kd, self._kx = g.kp, g.ki, g.kd, g.Kx
        self._rate_ff = 1.0 if g.rate_feedforward else 0.0
        self._limit = p.torque_limit
        self._back_calc = g.anti_windup == "back_calculation"
        self._kt = self.dt / g.tracking_time_s
        self._zone = g.integral_zone
        self._ff_gain = g.alpha * float(self.model.M[0, 0])
        self._ff_value = g.feedforward == "filtered_reference"
        self._beta = g.beta
        if g.beta > 0:
            b = g.beta
            A = np.array([[0.0, 1.0], [-1.0 / b**2, -2.0 / b]])
            B = np.array([[0.0], [1.0 / b**2]])
            aug = np.zeros((3, 3))
            aug[:2, :2], aug[:2, 2:] = A, B
            E = scipy.linalg.expm(aug * self.dt)
            self._Phi = tuple(map(tuple, E[:2, :2].tolist()))
            self._Gam = (float(E[0, 2]), float(E[1, 2]))
            self._Cf = (-1.0 / b**2, -2.0 / b, 1.0 / b**2)  # accel = c·x + d·u

    def reset(self) -> None:
        self._primed = False
        self._integral = 0.0  # [N m]
        self._v = 0.0  # [rad/s] filtered dȳ/dt
        self._y_prev = 0.0  # [rad]
        self._x0 = 0.0  # feed-forward filter state: filtered value [rad] (or accel)
        self._x1 = 0.0  # and its rate
        self._offset = TransferOffset(self.dt)

    def tip_proxy(self, m: Measurement) -> float:
        """ȳ = y_MIR/(R+L) [rad] from the encoder and the modal estimate."""
        return m.hub_angle - float(np.dot(self._w, m.modal))

    def _prime(self, y: float, ref: RefSample, rate: float = 0.0) -> None:
        """Start the compensator at rate ``rate`` [rad/s] and the feed-forward filter at rest."""
        self._v = rate
        self._y_prev = y - rate * self.dt  # the next Tustin update then returns ≈ rate
        if self._ff_value:
            self._x0, self._x1 = y, 0.0
        else:
            self._x0, self._x1 = ref.accel, 0.0
        self._primed = True

    def _ff_output(self, ref: RefSample) -> float:
        """α·J_t·a_f for this cycle from the filter's current state (does not advance it)."""
        if self._ff_gain == 0.0:
            return 0.0
        if self._beta == 0.0:
            return self._ff_gain * ref.accel
        if self._ff_value:
            c0, c1, d = self._Cf
            return self._ff_gain * (c0 * self._x0 + c1 * self._x1 + d * ref.value)
        return self._ff_gain * self._x0

    def _ff_advance(self, ref: RefSample) -> None:
        """Move the feed-forward filter one period on with this cycle's input."""
        if self._ff_gain == 0.0 or self._beta == 0.0:
            return
        u = ref.value if self._ff_value else ref.accel
        x0, x1 = self._x0, self._x1
        (p00, p01), (p10, p11) = self._Phi
        g0, g1 = self._Gam
        self._x0 = p00 * x0 + p01 * x1 + g0 * u
        self._x1 = p10 * x0 + p11 * x1 + g1 * u

    def _law(self, ref: RefSample, y: float, v: float) -> float:
        """kp·e + I + kd·(θ̇_d − v) + Kx·(θ̇_d − v) + τ_ff before saturation [N m]."""
        return (
            self._kp * (ref.value - y)
            + self._integral
            + self._kd * (ref.rate - v)
            + self._kx * (self._rate_ff * ref.rate - v)
            + self._ff_output(ref)
        )

    def update(self, m: Measurement, ref: RefSample) -> float:
        """Torque [N m], saturated at the rig's limit. Real-time path."""
        y = self.tip_proxy(m)
        if not self._primed:
            self._prime(y, ref)
        v = self._fa * self._v + self._fb * (y - self._y_prev)
        self._v, self._y_prev = v, y
        raw = self._law(ref, y, v) + self._offset.next()
        self._ff_advance(ref)
        lim = self._limit
        tau = lim if raw > lim else (-lim if raw < -lim else raw)
        e = ref.value - y
        integral = self._integral
        if -self._zone < e < self._zone:
            integral += self._ki * e * self.dt
        if tau != raw:
            if self._back_calc:
                # Back-calculation that only unwinds: the correction (τ_sat − τ)·dt/T_t may
                # bring the integrator towards zero but never push it past zero (a saturating
                # feed-forward kick must not wind it the other way).
                corr = (tau - raw) * self._kt
                if integral * corr < 0.0:
                    integral = integral + corr if abs(corr) < abs(integral) else 0.0
            elif (e > 0.0) == (raw > 0.0):
                integral = self._integral  # clamping: no integration deeper into saturation
        self._integral = integral
        return tau

    def bumpless_from(self, m: Measurement, ref: RefSample, torque: float) -> None:
        """Take over from ``torque``: filters primed on this measurement, mismatch decaying.

        The compensator starts at the measured rate dȳ/dt = θ̇ − Σ(kᵢ/(R+L))q̂̇ᵢ (not at rest,
        or its output would jump by about Kx·θ̇ within a few cycles). The remaining difference
        between ``torque`` and the law is a transfer offset decaying with 0.2 s rather than
        loaded into the integrator: with ki/kp ≈ 0.04 1/s the integrator would hold it for tens
        of seconds.
        """
        y = self.tip_proxy(m)
        rate = m.hub_rate - float(np.dot(self._w, m.modal_rate))
        self._prime(y, ref, rate)
        v = self._fa * self._v + self._fb * (y - self._y_prev)  # what update() will compute
        self._offset.arm(torque - self._law(ref, y, v))
