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

What ȳ is built from (``estimate``): ``"observer"`` (default) takes θ, q and their rates from
the delay observer (``observer.DelayObserver``: Kalman filter on encoder and gauges, predicted
over the rig's transport delay to the instant the torque lands) and realises the compensator as
Kx·ωf/(s + ωf) on the observer's dȳ/dt (the same transfer as Kx·s/(s/ωf+1) on ȳ, without
differencing the filter's corrections). ``"filtered"`` (preset ``"paper"``) is the paper's loop
on the encoder and the 3-gauge q̂: unstable from ≈ 0.62 ms of delay, and 0.22 N·m rms of
quantisation chatter at rest. Measured on the sim rig (5 modes, 4096 counts, 5 mV rms gauge
noise), 1.57 rad step, same gains: observer settles in 0.798 / 0.800 / 0.801 s at 0 / 1 / 2 ms,
0.010 N·m rms after 3 s, nothing saturated; delay margin 5.2 / 6.3 / 7.4 ms, gain margin
1.6 / 1.6 / 1.5 (``controlcore.margins``). Integral, compensator and feed-forward use the
measured interval between readings.

Bumpless transfer: see :meth:`PassivityPID.bumpless_from` (filters primed on the measurement,
the remaining difference a decaying transfer offset).
"""

from __future__ import annotations

import math
from typing import Any, ClassVar, Literal

import numpy as np
import numpy.typing as npt
from pydantic import Field

from ..model import FlexLinkModel
from ..signals import Measurement, RefSample
from .base import Controller, Gains, TransferOffset, register
from .linear import LinearForm, input_names, series
from .observer import ObserverGains, build_observer

__all__ = ["PassivityPID", "PassivityPIDGains", "mir_rate_residues", "PRESETS"]

#: Named gain sets. "paper": the SI gains of PHYSICS.md §5 on the delay-free loop, fed by the
#: estimator's 3-gauge q̂ (for comparison); "robust": the defaults, which survive the delay.
PRESETS: dict[str, dict[str, Any]] = {
    "robust": {},
    "paper": {"kp": 1.5, "Kx": 0.6, "ki": 0.06, "wf": 400.0, "estimate": "filtered"},
}

FloatArray = npt.NDArray[np.float64]
ComplexArray = npt.NDArray[np.complex128]


class PassivityPIDGains(ObserverGains):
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
    PRESETS: ClassVar[dict[str, dict[str, Any]]] = PRESETS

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
        # Tustin of s/(s/wf + 1): v[k] = a v[k-1] + b (y[k] - y[k-1]), a, b of the interval.
        self._tau_f = 1.0 / g.wf
        self._fa, self._fb = self._tustin(self.dt)
        self._kp, self._ki, self._kd, self._kx = g.kp, g.ki, g.kd, g.Kx
        self._rate_ff = 1.0 if g.rate_feedforward else 0.0
        self._limit = p.torque_limit
        self._back_calc = g.anti_windup == "back_calculation"
        self._tracking_time = g.tracking_time_s
        self._zone = g.integral_zone
        self._ff_gain = g.alpha * float(self.model.M[0, 0])
        self._ff_value = g.feedforward == "filtered_reference"
        self._beta = g.beta
        if g.beta > 0:
            b = g.beta
            self._Phi, self._Gam = self._ff_step(self.dt)
            self._Cf = (-1.0 / b**2, -2.0 / b, 1.0 / b**2)  # accel = c·x + d·u
        self._observer = build_observer(self, g)
        if self._observer is not None:
            n1 = self.model.n_modes + 1
            row = np.zeros(self.model.n_states)
            row[:n1] = self.model.mir_row(g.modal_weights) / self._arm  # ȳ over s
            self._mir_row = row
            rate_row = np.zeros(self.model.n_states)
            rate_row[n1:] = row[:n1]  # dȳ/dt over s
            self._mir_rate_row = rate_row
        self._lp = math.exp(-g.wf * self.dt)  # ZOH low-pass ωf/(s+ωf) of the observer's rate

    def _tustin(self, h: float) -> tuple[float, float]:
        t2 = 2.0 * self._tau_f
        return (t2 - h) / (t2 + h), 2.0 / (t2 + h)

    def _ff_step(self, h: float) -> tuple[tuple, tuple]:
        """Exact (ZOH) step of the feed-forward filter 1/(βs+1)² over h [s], in closed form
        (a double pole at −1/β: e^{Ah} = e^{−h/β}(I + h(A + I/β))), so a late reading costs
        one exp, not an expm."""
        b = self._beta
        e = math.exp(-h / b)
        phi = ((e * (1.0 + h / b), e * h), (-e * h / b**2, e * (1.0 - h / b)))
        gam = (1.0 - e * (1.0 + h / b), e * h / b**2)
        return phi, gam

    def reset(self) -> None:
        self._primed = False
        self._integral = 0.0  # [N m]
        self._v = 0.0  # [rad/s] filtered dȳ/dt
        self._y_prev = 0.0  # [rad]
        self._x0 = 0.0  # feed-forward filter state: filtered value [rad] (or accel)
        self._x1 = 0.0  # and its rate
        self._t_prev = math.nan
        self._offset = TransferOffset(self.dt)
        if self._observer is not None:
            self._observer.reset()

    def tip_proxy(self, m: Measurement) -> float:
        """ȳ = y_MIR/(R+L) [rad]: from the encoder and the modal estimate, or (observer) the
        filter's state predicted to the instant the torque lands (call after its correction)."""
        if self._observer is not None:
            return float(self._mir_row.dot(self._observer.land()))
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

    def _ff_advance(self, ref: RefSample, h: float) -> None:
        """Move the feed-forward filter on by the interval h [s] with this cycle's input."""
        if self._ff_gain == 0.0 or self._beta == 0.0:
            return
        u = ref.value if self._ff_value else ref.accel
        x0, x1 = self._x0, self._x1
        if h == self.dt:
            (p00, p01), (p10, p11) = self._Phi
            g0, g1 = self._Gam
        else:  # a late or early reading: the exact step over the measured interval
            (p00, p01), (p10, p11) = (step := self._ff_step(h))[0]
            g0, g1 = step[1]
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
        h = self._interval(m.t)
        obs = self._observer
        if obs is not None:
            obs.correct(m)
        y = self.tip_proxy(m)
        if not self._primed:
            self._prime(y, ref)
        if obs is not None:
            # C(s) = Kx·s/(s/ωf+1) on ȳ realised as Kx·ωf/(s+ωf) on the observer's dȳ/dt:
            # the same law, without differencing the filter's corrections.
            lp = self._lp if h == self.dt else math.exp(-h / self._tau_f)
            v = lp * self._v + (1.0 - lp) * float(self._mir_rate_row.dot(obs.land()))
        else:
            fa, fb = (self._fa, self._fb) if h == self.dt else self._tustin(h)
            v = fa * self._v + fb * (y - self._y_prev)
        self._v, self._y_prev = v, y
        raw = self._law(ref, y, v) + self._offset.next(h)
        self._ff_advance(ref, h)
        lim = self._limit
        tau = lim if raw > lim else (-lim if raw < -lim else raw)
        e = ref.value - y
        integral = self._integral
        if -self._zone < e < self._zone:
            integral += self._ki * e * h
        if tau != raw:
            if self._back_calc:
                # Back-calculation that only unwinds: the correction (τ_sat − τ)·h/T_t may
                # bring the integrator towards zero but never push it past zero (a saturating
                # feed-forward kick must not wind it the other way).
                corr = (tau - raw) * h / self._tracking_time
                if integral * corr < 0.0:
                    integral = integral + corr if abs(corr) < abs(integral) else 0.0
            elif (e > 0.0) == (raw > 0.0):
                integral = self._integral  # clamping: no integration deeper into saturation
        self._integral = integral
        if obs is not None:
            obs.commit(tau)
        return tau

    def bumpless_from(self, m: Measurement, ref: RefSample, torque: float) -> None:
        """Take over from ``torque``: filters primed on this measurement, mismatch decaying.

        The compensator starts at the measured rate dȳ/dt = θ̇ − Σ(kᵢ/(R+L))q̂̇ᵢ (not at rest,
        or its output would jump by about Kx·θ̇ within a few cycles). The remaining difference
        between ``torque`` and the law is a transfer offset decaying with 0.2 s rather than
        loaded into the integrator: with ki/kp ≈ 0.04 1/s the integrator would hold it for tens
        of seconds.
        """
        obs = self._observer
        if obs is not None:
            obs.reset()
            obs.prime(m, rates=True, torque=torque)
            obs.correct(m)  # update() corrects this same reading again, to the same ŝ
        y = self.tip_proxy(m)
        rate = m.hub_rate - float(np.dot(self._w, m.modal_rate))
        self._prime(y, ref, rate)
        if obs is not None:  # what update() will compute
            v = self._lp * self._v + (1 - self._lp) * float(self._mir_rate_row.dot(obs.land()))
        else:
            v = self._fa * self._v + self._fb * (y - self._y_prev)
        self._offset.arm(torque - self._law(ref, y, v))

    def linear_form(self, estimator: Any = None) -> LinearForm:
        """(θ, ε…, θ_d) → τ about a set-point (no saturation; the integrator inside its zone).

        States: [estimator or observer] then (v[k−1], ȳ[k−1], I, x₀, x₁) of the compensator,
        the integrator and the feed-forward filter (driven by θ_d only).
        """
        n_g = len(self.model.params.gauge_positions)
        inputs = input_names(n_g)
        obs = self._observer
        if obs is not None:
            front = obs.linear_form(inputs)
            y_row = np.append(self._mir_row, 0.0)  # ȳ over (ŝ_land, θ_d)
        else:
            est = self._estimator(estimator)
            outs = est.linear_outputs()
            est_form = est.linear_form()
            front = LinearForm(
                est_form.A,
                est_form.B,
                np.vstack([est_form.C, np.zeros((1, est_form.n_states))]),
                np.vstack([est_form.D, np.eye(len(inputs))[-1:]]),
                inputs,
                (*outs, "reference"),
            )
            y_row = np.zeros(len(outs) + 1)
            y_row[outs.index("hub_angle")] = 1.0
            for i, w in enumerate(self._w):
                y_row[outs.index(f"modal_{i}")] = -w
        rate_row = None
        if obs is not None:
            rate_row = np.append(self._mir_rate_row, 0.0)
        law = self._law_form(y_row, front.outputs, rate_row)
        if obs is not None:
            return obs.closed_law_form(law, inputs)
        return series(front, law)

    def _law_form(self, y_row, names: tuple[str, ...], rate_row=None) -> LinearForm:
        """The compensator, integrator, feed-forward and law on inputs ``names`` (…, θ_d)."""
        dt, fa, fb = self.dt, self._fa, self._fb
        kdx = self._kd + self._kx
        ny = len(names)
        r_col = np.zeros(ny)
        r_col[-1] = 1.0
        ff = self._ff_gain != 0.0 and self._beta > 0.0
        nz = 5
        A, B = np.zeros((nz, nz)), np.zeros((nz, ny))
        C, D = np.zeros((1, nz)), np.zeros((1, ny))
        if rate_row is None:  # v = fa z0 − fb z1 + fb ȳ (Tustin of the angle)
            v_c, v_d = np.array([fa, -fb, 0, 0, 0]), fb * y_row
        else:  # v = lp z0 + (1 − lp) dȳ/dt (low-pass of the observer's rate)
            v_c, v_d = np.array([self._lp, 0, 0, 0, 0]), (1 - self._lp) * rate_row
        A[0], B[0] = v_c, v_d
        B[1] = y_row
        A[2, 2] = 1.0
        B[2] = self._ki * dt * (r_col - y_row)
        C[0] = -kdx * v_c
        C[0, 2] = 1.0
        D[0] = self._kp * (r_col - y_row) - kdx * v_d
        if ff:
            (p00, p01), (p10, p11) = self._Phi
            g0, g1 = self._Gam
            A[3:, 3:] = [[p00, p01], [p10, p11]]
            u_col = r_col  # filtered_reference filters θ_d; reference_accel sees 0 at a step
            if self._ff_value:
                B[3], B[4] = g0 * u_col, g1 * u_col
                c0, c1, d = self._Cf
                C[0, 3] += self._ff_gain * c0
                C[0, 4] += self._ff_gain * c1
                D[0] += self._ff_gain * d * r_col
            else:
                C[0, 3] += self._ff_gain
        return LinearForm(A, B, C, D, names)
