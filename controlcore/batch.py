"""The fast engine over N gain sets at once: one closed loop per column of a (rows, N) array.

``run_batch(spec, points)`` runs ``spec`` (an ``ExperimentSpec``) once per gain set in
``points`` (dicts of gain changes over ``spec.controller.gains``) and returns, per point, the
metrics of the run and, if asked, the logged signals. What it models is what
``run_experiment(spec, engine="fast")`` models, plus the rig's transport delay:

    plant (exact ZOH, the rig's modes, delay line of any length) → quantised encoder and ideal
    gauges → the law's estimator (Tustin rates and 3-gauge modal estimate, or the Kalman
    observer predicted over the delay) → law → saturation → (the observer sees the saturated
    torque, as ``commit`` does)

Why it can be batched: with ideal gauges everything between the torque and the law's inputs
is linear, and the estimator's dynamics do not depend on the law's gains (kp, kv, g, kd...):
the observer and the rate filters see the torque, not the gains. So all points of one
*dynamics group* (same estimator design) share one matrix F and one state layout, a step is
one matrix product F·X over the (rows, N) state plus per-point dot products for the torque
(its law row), and the only nonlinearities left (encoder floor, saturation, the LQR's
conditional integrator, the supervisor's limit checks) are elementwise over the N points.

Laws covered: ``joint_pd``; ``strain_feedback`` (variant linear; estimate observer or
filtered; M₀ from the modal estimate or one gauge); ``lqr`` (with its conditional
integrator). ``passivity_pid`` and ``strain_feedback``'s ``paper_integral`` variant are
refused (``BatchUnsupported``): run them with ``run_experiment``.
``tests/controlcore/test_batch.py`` checks every point against ``run_experiment(engine="fast")``.

``supervise=True`` adds the supervisor's per-cycle checks (hub-angle and tip-deflection
limits, non-finite torque, the oscillation/chatter detector and the I²t model, with the shipped
``SafetyLimits``): a point that would FAULT stops there (zero torque, metrics frozen) and
reports the supervisor's reason. Without it (the default) the loop runs on, as the fast engine.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
from threadpoolctl import threadpool_limits

from . import safety
from .analysis import STEP_KINDS
from .controllers.base import Controller
from .controllers.choice import ControllerChoice
from .controllers.linear import LinearForm, input_names
from .controllers.observer import held_input_matrices
from .estimation import Estimator
from .experiment import ExperimentSpec
from .loop import design_model
from .model import FlexLinkModel
from .plant import Plant
from .safety import OscillationDetector, SafetyLimits, ThermalModel
from .sensors import Encoder

__all__ = ["BatchResult", "BatchUnsupported", "run_batch", "RECORDABLE", "LoopParts",
           "loop_parts", "check_supported"]  # fmt: skip

FloatArray = npt.NDArray[np.float64]

#: Signals ``run_batch(record=...)`` can log, each (steps, N), with the fast engine's names.
RECORDABLE = (
    "torque", "torque_requested", "hub_angle", "tip_deflection", "true_hub_angle",
    "true_tip_angle", "true_tip_deflection", "reference",
)  # fmt: skip
#: Outputs of the state computed in the step's matrix product (rows after the state).
_OUTPUTS = ("true_hub_angle", "true_tip_angle", "true_tip_deflection", "tip_deflection")
#: Mode codes of ``BatchResult.mode``.
IDLE, FAULT = 0, 3


class BatchUnsupported(ValueError):
    """A controller (or variant) the batch engine does not model; ``field`` names why."""

    def __init__(self, message: str, field: str = "controller") -> None:
        super().__init__(message)
        self.field = field


# --- controller fronts and law rows -------------------------------------------------------
@dataclass(frozen=True)
class _Front:
    """The gain-independent part of a law: its estimator as z⁺ = A z + B u, φ = C z + D u with
    u = (θ, ε…, θ_d, τ) (τ the saturated torque of this cycle) and named outputs φ."""

    form: LinearForm
    names: tuple[str, ...]


@dataclass
class _Rows:
    """Per-point law: τ = k_phi·φ + k_ref·θ_d + k_rate·θ̇_d + k_acc·θ̈_d − k_int·I (N points)."""

    k_phi: FloatArray  # (N, nφ)
    k_ref: FloatArray
    k_rate: FloatArray
    k_acc: FloatArray
    k_int: FloatArray | None = None  # LQR: kz
    zone: FloatArray | None = None  # LQR: integral zone [rad]


def _estimator_front(est: Estimator) -> _Front:
    f = est.linear_form()
    # the estimator does not see the torque: a zero τ column
    B = np.hstack([f.B, np.zeros((f.B.shape[0], 1))])
    D = np.hstack([f.D, np.zeros((f.D.shape[0], 1))])
    form = LinearForm(f.A, B, f.C, D, (*f.inputs, "torque"), f.outputs)
    return _Front(form, f.outputs)


def _observer_front(obs: Any, n_gauges: int, theta_hat: bool = False) -> _Front:
    f = obs.linear_form(input_names(n_gauges))
    C, D, outs = f.C[:-1], f.D[:-1], f.outputs[:-1]  # drop the θ_d passthrough
    if theta_hat:  # θ̂[k|k] = e₀·((I−LC)x̄ + L y): what the LQR integrates
        b = obs.linear_blocks()
        c = np.zeros(f.A.shape[0])
        c[: obs.ns] = b["IminusLC"][0]
        d = np.zeros(D.shape[1])
        d[: obs.n_meas] = b["L"][0]
        C, D, outs = np.vstack([C, c]), np.vstack([D, d]), (*outs, "theta_hat")
    form = LinearForm(f.A, f.B, C, D, f.inputs, outs)
    return _Front(form, outs)


def _rows(n: int, n_phi: int) -> _Rows:
    return _Rows(np.zeros((n, n_phi)), np.zeros(n), np.zeros(n), np.zeros(n))


def _law_joint_pd(ctrl: Controller, gains: list[Any], est: Estimator) -> tuple[_Front, _Rows]:
    front = _estimator_front(est)
    rows = _rows(len(gains), len(front.names))
    ia, ir = front.names.index("hub_angle"), front.names.index("hub_rate")
    for i, g in enumerate(gains):
        rows.k_phi[i, ia], rows.k_phi[i, ir] = -g.kp, -g.kd
        rows.k_ref[i], rows.k_rate[i] = g.kp, g.kd
    return front, rows


def _law_strain(ctrl: Controller, gains: list[Any], est: Estimator) -> tuple[_Front, _Rows]:
    if ctrl.gains.variant != "linear":
        raise BatchUnsupported(
            "strain_feedback variant paper_integral is nonlinear (g·σ·z): use run_experiment",
            "controller.gains.variant",
        )
    p = ctrl.model.params
    n_g = len(p.gauge_positions)
    moment_per_strain = p.flexural_rigidity * 2.0 / p.beam_thickness
    obs = ctrl._observer
    if obs is None:
        front = _estimator_front(est)
        names = front.names
        rows = _rows(len(gains), len(names))
        ia, ir = names.index("hub_angle"), names.index("hub_rate")
        for i, g in enumerate(gains):
            rows.k_phi[i, ia], rows.k_phi[i, ir] = -g.kp, -g.kv
            if g.moment_source == "gauge":
                rows.k_phi[i, names.index(f"strain_{g.gauge_index}")] = g.g * moment_per_strain
            else:
                rows.k_phi[i, names.index("root_moment")] = g.g
            rows.k_ref[i], rows.k_rate[i] = g.kp, g.kv
        return front, rows
    front = _observer_front(obs, n_g)
    model = ctrl.model
    rate_i = model.n_modes + 1
    rows = _rows(len(gains), len(front.names))
    m_root = model.output_matrix("root_moment")[0]
    S = model.output_matrix("strain")
    for i, g in enumerate(gains):
        mrow = moment_per_strain * S[g.gauge_index] if g.moment_source == "gauge" else m_root
        k = rows.k_phi[i]
        k[: model.n_states] = g.g * mrow
        k[0] -= g.kp
        k[rate_i] -= g.kv
        rows.k_ref[i], rows.k_rate[i] = g.kp, g.kv
    return front, rows


def _law_lqr(ctrls: list[Controller], est: Estimator) -> tuple[_Front, _Rows]:
    first = ctrls[0]
    n_g = len(first.model.params.gauge_positions)
    front = _observer_front(first._observer, n_g, theta_hat=True)
    ns = first.model.n_states
    rows = _rows(len(ctrls), len(front.names))
    rows.k_int, rows.zone = np.zeros(len(ctrls)), np.zeros(len(ctrls))
    for i, c in enumerate(ctrls):
        K = c._K
        # τ = −K·x + K₀θ_d + K_rate·θ̇_d − kz·z + J_t·θ̈_d + b_R·θ̇_d  (LQR._law)
        rows.k_phi[i, :ns] = -K
        rows.k_ref[i] = K[0]
        rows.k_rate[i] = K[c._rate_idx] + c._br
        rows.k_acc[i] = c._jt
        rows.k_int[i] = c._kz if c._has_int else 0.0
        rows.zone[i] = c._zone if c._has_int else 0.0
    return front, rows


def _dynamics_key(name: str, gains: Any) -> tuple:
    """Gains that change the estimator's design: points differing only elsewhere share one F."""
    if name == "joint_pd":
        return ()
    if name == "strain_feedback":
        return (gains.estimate, gains.observer_torque_noise, gains.observer_strain_noise)
    if name == "lqr":
        return (gains.torque_noise, gains.modal_noise, gains.encoder_noise, gains.strain_noise)
    raise BatchUnsupported(
        f"controller {name!r} is not batched (joint_pd, strain_feedback, lqr are): "
        "use run_experiment",
        "controller.name",
    )


def check_supported(name: str, gains: Any) -> None:
    """Raise ``BatchUnsupported`` (naming the field) for a law or variant not batched."""
    _dynamics_key(name, gains)
    if name == "strain_feedback" and gains.variant != "linear":
        raise BatchUnsupported(
            "strain_feedback variant paper_integral is nonlinear (g·σ·z): use run_experiment",
            "controller.gains.variant",
        )


# --- the sampled loop ---------------------------------------------------------------------
@dataclass
class LoopParts:
    """One dynamics group's loop over X = (s [plant], line [commands in flight], z [front]).

    Linear part X⁺ = F X + f_θ θ + f_τ τ + f_r θ_d; the torque τ = W_i·X + w_θ,i θ + ...;
    ``outputs`` rows over X (true hub/tip angle, true and estimated tip deflection).
    """

    F: FloatArray
    f_theta: FloatArray
    f_tau: FloatArray
    f_ref: FloatArray
    W: FloatArray  # (N, w)
    w_theta: FloatArray  # (N,)
    w_ref: FloatArray  # (N,) on θ_d (law + front's passthrough)
    rows: _Rows
    out: FloatArray  # (n_out, w)
    theta_hat: FloatArray | None  # (w,) and its θ coefficient in theta_hat_theta
    theta_hat_theta: float
    n_plant: int
    n_line: int
    front: _Front | None = None
    dt_int: float = 0.0  # [s] the LQR integrator's step (the loop period)


def _assemble(
    truth: FlexLinkModel, front: _Front, rows: _Rows, dt: float, delay_s: float,
    est: Estimator, phi: FloatArray | None = None, gam: FloatArray | None = None,
) -> LoopParts:  # fmt: skip
    if phi is None or delay_s > 0:
        Phi, G = held_input_matrices(truth.A, truth.B, dt, delay_s)
    else:  # the fast engine's own Φ, Γ (bit for bit)
        Phi, G = phi, [gam]
    nt, N = truth.n_states, len(G) - 1
    f = front.form
    nz = f.n_states
    w = nt + N + nz
    S = truth.output_matrix("strain")
    ng = S.shape[0]
    Bth, Beps, Bref, Btau = f.B[:, 0], f.B[:, 1 : 1 + ng], f.B[:, 1 + ng], f.B[:, 2 + ng]
    Dth, Deps, Dref = f.D[:, 0], f.D[:, 1 : 1 + ng], f.D[:, 1 + ng]
    F = np.zeros((w, w))
    F[:nt, :nt] = Phi
    for i in range(1, N + 1):
        F[:nt, nt + i - 1] = G[i]
    if N > 1:
        F[nt + 1 : nt + N, nt : nt + N - 1] = np.eye(N - 1)
    F[nt + N :, :nt] = Beps @ S
    F[nt + N :, nt + N :] = f.A
    f_theta = np.zeros(w)
    f_theta[nt + N :] = Bth
    f_tau = np.zeros(w)
    f_tau[:nt] = G[0]
    if N:
        f_tau[nt] = 1.0
    f_tau[nt + N :] = Btau
    f_ref = np.zeros(w)
    f_ref[nt + N :] = Bref
    # φ = C z + D_θ θ + D_ε S s + D_r θ_d, over X: P (nφ, w)
    P = np.zeros((len(front.names), w))
    P[:, :nt] = Deps @ S
    P[:, nt + N :] = f.C
    W = rows.k_phi @ P
    w_theta = rows.k_phi @ Dth
    w_ref = rows.k_phi @ Dref + rows.k_ref
    out = np.zeros((len(_OUTPUTS), w))
    out[0, :nt] = truth.output_matrix("hub_angle")[0]
    out[1, :nt] = truth.output_matrix("tip_angle")[0]
    out[2, :nt] = truth.output_matrix("tip_deflection")[0]
    out[3, :nt] = est.tip_row @ est.decoupler.estimator_matrix @ S
    theta_hat, th_theta = None, 0.0
    if "theta_hat" in front.names:
        j = front.names.index("theta_hat")
        theta_hat, th_theta = P[j], float(Dth[j])
    return LoopParts(F, f_theta, f_tau, f_ref, W, w_theta, w_ref, rows, out, theta_hat,
                     th_theta, nt, N, front, dt)  # fmt: skip


# --- results ------------------------------------------------------------------------------
@dataclass
class BatchResult:
    """Per point (index i of ``points``): metrics arrays (N,), the end mode and reason, and the
    logged signals ``signals[name]`` (steps, N) when asked for. Time t[k] = k·dt [s]."""

    t: FloatArray
    metrics: dict[str, FloatArray]
    mode: npt.NDArray[np.int8]  # IDLE (0) or FAULT (3)
    reason: list[str]
    fault_time_s: FloatArray  # nan when no fault
    signals: dict[str, FloatArray] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def n(self) -> int:
        return int(self.mode.size)

    def point_metrics(self, i: int) -> dict[str, Any]:
        """Point i's metrics as plain floats (inf/nan kept)."""
        out: dict[str, Any] = {k: float(v[i]) for k, v in self.metrics.items()}
        out["mode"] = "FAULT" if self.mode[i] == FAULT else "IDLE"
        out["reason"] = self.reason[i]
        return out


#: Metric names of ``BatchResult.metrics`` (step ones only for a step-like reference).
METRICS = (
    "settling_time_s", "overshoot_pct", "rise_time_s", "final_value_rad",
    "peak_tip_deflection_m", "peak_torque_nm", "torque_rms_nm", "saturation_fraction",
    "duration_s",
)  # fmt: skip


class _StepTracker:
    """``analysis.step_metrics`` of one signal, accumulated sample by sample over N points."""

    def __init__(self, n: int, steps: int, dt: float, target: float, initial: float,
                 t_step: float, band: float = 0.02, tail: float = 0.05) -> None:  # fmt: skip
        t = np.arange(steps) * dt
        after = t >= t_step - 1e-12
        self.i0 = int(np.argmax(after)) if np.any(after) else steps
        self.t, self.t_step = t, t_step
        self.target, self.y0 = target, initial
        self.move = target - initial
        self.sgn = 1.0 if self.move > 0 else -1.0
        self.band = band * abs(self.move)
        self.n_tail = max(1, int(round(tail * (steps - self.i0))))
        self.tail_from = steps - self.n_tail
        self.last_out = np.full(n, -1, dtype=np.int64)
        self.peak = np.full(n, -np.inf)
        self.tail_sum = np.zeros(n)
        self.cross = {0.1: np.full(n, np.inf), 0.9: np.full(n, np.inf)}
        self.prev = np.zeros(n)
        self._dev = np.empty(n)
        self._open = True

    def update(self, k: int, y: FloatArray, live: npt.NDArray[np.bool_], all_live: bool) -> None:
        if k < self.i0:
            return
        dev = np.subtract(y, self.target, out=self._dev)
        if all_live:
            self.last_out[np.abs(dev) > self.band] = k
            np.maximum(self.peak, dev if self.sgn > 0 else -dev, out=self.peak)
        else:
            self.last_out[(np.abs(dev) > self.band) & live] = k
            np.maximum(self.peak, np.where(live, self.sgn * dev, -np.inf), out=self.peak)
        if k >= self.tail_from:
            self.tail_sum += y
        if self._open:  # some point has not crossed 10 % or 90 % yet
            prog = (y - self.y0) / self.move
            tk = self.t[k] - self.t_step
            t_prev = self.t[k - 1] - self.t_step if k > 0 else tk
            self._open = False
            for level, when in self.cross.items():
                pending = np.isinf(when) & live
                if not np.any(pending):
                    continue
                self._open = True
                new = pending & (prog >= level)
                if np.any(new):
                    if k == self.i0:
                        when[new] = tk
                    else:
                        p0, p1 = self.prev[new], prog[new]
                        den = p1 - p0
                        frac = np.where(den != 0, (level - p0) / np.where(den != 0, den, 1.0), 0)
                        when[new] = t_prev + frac * (tk - t_prev)
            self.prev = prog

    def finish(self, steps: int) -> dict[str, FloatArray]:
        last = self.last_out
        settle = np.where(last < 0, self.t[self.i0] - self.t_step, np.inf)
        inside = (last >= 0) & (last < steps - 1)
        settle[inside] = self.t[last[inside] + 1] - self.t_step
        with np.errstate(invalid="ignore"):
            rise = self.cross[0.9] - self.cross[0.1]
        return {
            "settling_time_s": settle,
            "overshoot_pct": np.maximum(0.0, 100.0 * self.peak / abs(self.move)),
            "rise_time_s": rise,
            "final_value_rad": self.tail_sum / self.n_tail,
        }


class _Watch:
    """The supervisor's per-cycle checks over N points (``controlcore.safety``)."""

    def __init__(self, n: int, dt: float, limits: SafetyLimits) -> None:
        self.lim = limits
        det = OscillationDetector(limits, dt)
        self.det, self.dt = det, dt
        self.w = det.n
        self.raw = np.zeros((self.w, n))
        self.hp_sq = np.zeros((self.w, n))
        self.sat = np.zeros((self.w, n), dtype=np.int16)
        self.rev = np.zeros((self.w, n), dtype=np.int16)
        self.sum_sq = np.zeros(n)
        self.recent_sq = np.zeros(n)
        self.n_sat = np.zeros(n, dtype=np.int64)
        self.n_rev = np.zeros(n, dtype=np.int64)
        self.x1, self.x2, self.y1, self.y2 = (np.zeros(n) for _ in range(4))
        self.sign = np.zeros(n, dtype=np.int8)
        self.still = 0
        self.last_ref = math.nan
        self.k = 0
        self.therm_alpha = ThermalModel(limits, dt).alpha
        self.therm_inv = 1.0 / limits.thermal_continuous_torque_nm**2
        self.load = np.zeros(n)
        self.div = _Divergence(n, dt, limits, det) if _Divergence.applies(limits) else None
        self._y = np.zeros(n)

    def osc(self, wanted: FloatArray, applied: FloatArray, ref_value: float,
            ref_rate: float) -> tuple[FloatArray, FloatArray]:  # fmt: skip
        """One cycle of the detector; (oscillation trips, chatter trips) as bool arrays."""
        d, i = self.det, self.k % self.w
        b0, b1, b2 = d._b
        a1, a2 = d._a
        y = b0 * applied + b1 * self.x1 + b2 * self.x2 - a1 * self.y1 - a2 * self.y2
        self.x2, self.x1, self.y2, self.y1 = self.x1, applied.copy(), self.y1, y
        self._y = y
        sq = y * y
        self.sum_sq += sq - self.hp_sq[i]
        self.recent_sq += sq - self.hp_sq[i - d.half]
        self.hp_sq[i] = sq
        sat = (np.abs(wanted) >= d.cap).astype(np.int16)
        self.n_sat += sat - self.sat[i]
        self.sat[i] = sat
        band = 0.05 * d.cap
        sign = np.where(applied > band, 1, np.where(applied < -band, -1, self.sign)).astype(np.int8)
        rev = ((sign != self.sign) & (self.sign != 0)).astype(np.int16)
        self.sign = sign
        self.n_rev += rev - self.rev[i]
        self.rev[i] = rev
        self.raw[i] = applied
        self.still = self.still + 1 if (ref_value == self.last_ref and ref_rate == 0) else 0
        self.last_ref = ref_value
        self.k += 1
        if i == self.w - 1:
            self.sum_sq = np.sum(self.hp_sq, axis=0)
            self.recent_sq = np.sum(self.hp_sq[self.w - d.half :], axis=0)
        none = np.zeros(applied.size, dtype=bool)
        if self.k < self.w:
            return none, none
        osc = (self.n_sat > d.sat_limit) & (self.n_rev >= d.min_reversals)
        if self.still >= self.w:
            older = self.sum_sq - self.recent_sq
            chat = np.minimum(self.recent_sq, older) > d.chatter_sq_limit
        else:
            chat = none
        return osc, chat

    def heat(self, applied: FloatArray) -> FloatArray:
        self.load += self.therm_alpha * (applied * applied * self.therm_inv - self.load)
        return self.load

    def window_reason(self, j: int, chatter: bool) -> str:
        """The detector's own reason string for point j (its FFT of the window)."""
        d = self.det
        i = self.k % self.w
        d._raw = list(np.concatenate([self.raw[i:, j], self.raw[:i, j]]))
        d._k = 0  # the window is already in time order
        rms, hz = d._rms_and_frequency()
        if chatter:
            band_rms = math.sqrt(float(self.sum_sq[j]) / self.w)
            return (
                f"torque chatter: {band_rms:.2f} N·m rms above {d.band_hz:.0f} Hz at "
                f"{hz:.0f} Hz while the reference is still"
            )
        share = 100.0 * float(self.n_sat[j]) / self.w
        return (
            f"sustained oscillation: torque {rms:.2f} N·m rms at {hz:.0f} Hz, saturated "
            f"{share:.0f} % of the last {self.w * self.dt * 1e3:.0f} ms"
        )


class _Divergence:
    """``controlcore.divergence.DivergenceDetector`` (the supervisor's slow-divergence
    watchdog) over N points: the tracking error against the reference's span, and the growth
    of the high-passed torque (the chatter detector's own high-pass: same band, same
    coefficients) fitted over its block rms."""

    @staticmethod
    def applies(limits: SafetyLimits) -> bool:
        return getattr(safety, "DivergenceDetector", None) is not None and hasattr(
            limits, "divergence_rate_per_s"
        )

    def __init__(self, n: int, dt: float, lim: SafetyLimits, det: OscillationDetector) -> None:
        ref = safety.DivergenceDetector(
            dt, error_floor_rad=lim.divergence_error_floor_rad,
            reference_factor=lim.divergence_reference_factor,
            reference_window_s=lim.divergence_reference_window_s,
            torque_floor_nm=lim.divergence_torque_floor_nm, rate_per_s=lim.divergence_rate_per_s,
        )  # fmt: skip
        if ref._b != det._b or ref._a != det._a:
            raise RuntimeError("the divergence detector's high-pass differs from the chatter one")
        self.ref = ref  # the scalar detector: its constants, and the shared reference channel
        self.n_fit = ref.FIT_BLOCKS
        self.block_n = ref.block_n
        self.sq = np.zeros(n)
        self.log_rms = np.zeros((self.n_fit, n))
        self.n_blocks = 0
        self.x = np.asarray(ref._fit_x)
        self.rms = np.zeros(n)

    def update(self, error: FloatArray, y_hp: FloatArray, reference: float,
               start_error: FloatArray) -> tuple[npt.NDArray[np.bool_], ...]:  # fmt: skip
        """One cycle: (tripped, by torque growth, its slope [1/s], the reference span)."""
        r = self.ref
        if r._k == 0:
            self.start = start_error.copy()
        r._k += 1
        r._lo = min(r._lo, reference)
        r._hi = max(r._hi, reference)
        self.sq += y_hp * y_hp
        grow = np.zeros(error.size, dtype=bool)
        slope = np.zeros(error.size)
        if r._k % self.block_n == 0:
            r._ranges.append((r._lo, r._hi))
            r._lo, r._hi = math.inf, -math.inf
            self.rms = np.sqrt(self.sq / self.block_n)
            self.sq[:] = 0.0
            self.log_rms[self.n_blocks % self.n_fit] = np.log(np.maximum(self.rms, 1e-12))
            self.n_blocks += 1
            if self.n_blocks >= self.n_fit:
                order = [(self.n_blocks + i) % self.n_fit for i in range(self.n_fit)]
                ys = self.log_rms[order]  # oldest first, as the deque holds them
                mean = ys.mean(axis=0)
                slope = (self.x @ (ys - mean)) / r._fit_sxx
                ss_tot = np.sum((ys - mean) ** 2, axis=0)
                ss_res = np.sum((ys - mean - slope * self.x[:, None]) ** 2, axis=0)
                grow = ((self.rms >= r.torque_floor) & (slope >= r.rate) & (ss_tot > 0)
                        & (ss_res <= (1.0 - r.MIN_FIT_R2) * ss_tot))  # fmt: skip
        # the reference span is common to all points; the starting error is each point's
        lo = min([r._lo, *(q[0] for q in r._ranges)])
        hi = max([r._hi, *(q[1] for q in r._ranges)])
        span = np.full(error.size, hi - lo if hi >= lo else 0.0)
        if r._k <= r.ref_blocks * self.block_n:
            span = np.maximum(span, self.start)
        budget = r.error_floor + r.reference_factor * span
        return grow | (np.abs(error) > budget), grow, slope, span

    def reason(self, j: int, error: float, slope: float, span: float, by_torque: bool) -> str:
        r = self.ref
        if by_torque:
            return (
                f"slow divergence: torque above 30 Hz growing e-fold in {1.0 / slope:.2f} s, "
                f"now {self.rms[j]:.2f} N·m rms"
            )
        value = span
        budget = r.error_floor + r.reference_factor * value
        return (
            f"slow divergence: tracking error {abs(error):.3f} rad, beyond "
            f"{budget:.3f} rad ({r.reference_factor:g} x the reference's "
            f"{value:.3f} rad peak-to-peak + {r.error_floor:g} rad)"
        )


# --- the engine ---------------------------------------------------------------------------
@dataclass
class _Setup:
    spec: ExperimentSpec
    truth: FlexLinkModel
    design: FlexLinkModel
    dt: float
    delay_s: float
    steps: int
    est: Estimator
    phi: FloatArray
    gam: FloatArray


def _setup(spec: ExperimentSpec) -> _Setup:
    cfg = spec.rig_config()
    _check_rig(cfg)
    dt = 1.0 / spec.rate_hz
    rig = cfg.build(spec.rate_hz, "virtual")
    rig.configure()
    design = design_model(rig)
    truth = rig.model
    rig.close()
    steps = int(round(spec.duration_s / dt))
    est = Estimator(truth, dt, rate_cutoff_rad_s=300.0, modal_rate_cutoff_rad_s=600.0)
    plant = Plant(truth, dt)
    return _Setup(spec, truth, design, dt, float(cfg.actuator.delay_s), steps, est,
                  plant.Phi, plant.Gamma[:, 0].copy())  # fmt: skip


def _check_rig(cfg: Any) -> None:
    a = cfg.actuator
    for name, value in (("actuator.backlash_rad", a.backlash_rad),
                        ("actuator.coulomb_friction_nm", a.coulomb_friction_nm),
                        ("gauge_noise_v", cfg.gauge_noise_v),
                        ("gauge_offset_v", cfg.gauge_offset_v)):  # fmt: skip
        if value != 0.0:
            raise BatchUnsupported(f"rig.{name}={value!r}: the batch engine models an ideal "
                                   "drive train and gauges", f"rig.{name}")  # fmt: skip
    for name in ("motor", "gauge_filter_hz"):
        if getattr(cfg, name) is not None:
            raise BatchUnsupported(f"rig.{name}: the batch engine does not model it",
                                   f"rig.{name}")  # fmt: skip


def _point_gains(spec: ExperimentSpec, points: Sequence[dict[str, Any]]) -> list[Any]:
    cls = spec.controller.controller_class
    base = dict(spec.controller.gains)
    return [cls.Gains.model_validate({**base, **p}) for p in points]


def loop_parts(spec: ExperimentSpec, points: Sequence[dict[str, Any]],
               delay_s: float | None = None) -> list[tuple[npt.NDArray[np.int64], LoopParts]]:
    """(point indices, LoopParts) per dynamics group; ``delay_s`` overrides the plant's delay
    (the controllers keep their design delay: the delay-margin scan of ``controlcore.maps``)."""
    su = _setup(spec)
    return _groups(su, spec, points, su.delay_s if delay_s is None else delay_s)[0]


def _groups(su: _Setup, spec: ExperimentSpec, points: Sequence[dict[str, Any]],
            plant_delay: float) -> tuple[list[tuple[npt.NDArray[np.int64], LoopParts]],
                                         list[Controller]]:  # fmt: skip
    name = spec.controller.name
    gains = _point_gains(spec, points)
    keys: dict[tuple, list[int]] = {}
    for i, g in enumerate(gains):
        keys.setdefault(_dynamics_key(name, g), []).append(i)
    out, protos = [], []
    for idx in keys.values():
        g_grp = [gains[i] for i in idx]
        proto = ControllerChoice(name=name, gains=g_grp[0].model_dump()).build(
            su.design, su.dt, delay_s=su.delay_s
        )
        if name == "joint_pd":
            front, rows = _law_joint_pd(proto, g_grp, su.est)
        elif name == "strain_feedback":
            front, rows = _law_strain(proto, g_grp, su.est)
        else:
            ctrls = [proto] + [
                ControllerChoice(name=name, gains=g.model_dump()).build(
                    su.design, su.dt, delay_s=su.delay_s
                )
                for g in g_grp[1:]
            ]
            front, rows = _law_lqr(ctrls, su.est)
        parts = _assemble(su.truth, front, rows, su.dt, plant_delay, su.est, su.phi, su.gam)
        out.append((np.asarray(idx, dtype=np.int64), parts))
        protos.append(proto)
    return out, protos


def _references(su: _Setup, spec: ExperimentSpec, protos: list[Controller]) -> FloatArray:
    """(3, steps) value, rate, accel of the reference (one for all points).

    A shaper designed on each point's closed loop would give one reference per point: refused
    (give ``shaper_frequency_hz`` and ``shaper_damping`` to shape every point alike)."""
    r = spec.reference
    if r.shaper != "none" and (r.shaper_frequency_hz is None or r.shaper_damping is None):
        raise BatchUnsupported(
            "a shaper designed on each point's own closed loop differs per point: give "
            "reference.shaper_frequency_hz and reference.shaper_damping",
            "reference.shaper",
        )
    ref = r.build(su.design, loop_rate_hz=spec.rate_hz, controller=protos[0])
    t = np.arange(su.steps) * su.dt
    out = np.empty((3, su.steps))
    for k, tk in enumerate(t):
        s = ref.evaluate(float(tk))
        out[0, k], out[1, k], out[2, k] = s.value, s.rate, s.accel
    return out


def run_batch(
    spec: ExperimentSpec | dict[str, Any],
    points: Sequence[dict[str, Any]],
    *,
    record: Sequence[str] = (),
    supervise: bool = False,
    angle: str = "true_tip_angle",
    progress: Callable[[float], None] | None = None,
    limits: SafetyLimits | None = None,
    blas_threads: int | None = 1,
) -> BatchResult:
    """Run ``spec`` once per gain set in ``points`` (N dicts of gain changes) in one batch.

    ``record``: names from ``RECORDABLE`` to log (steps, N each: mind the memory).
    ``supervise``: add the supervisor's checks (FAULT stops a point). ``angle``: the signal
    the step metrics measure (``true_tip_angle``, ``true_hub_angle``, ``hub_angle`` [encoder]).
    ``progress(fraction)`` is called about every 5 % of the steps. ``blas_threads``: threads
    of the step's matrix product (1 by default: its matrices are small, and a threaded BLAS
    on a shared machine waits on busy cores: 6x slower measured under load; None: BLAS's own).
    """
    s = spec if isinstance(spec, ExperimentSpec) else ExperimentSpec.model_validate(spec)
    if not points:
        raise ValueError("points must hold at least one gain set")
    bad = [r for r in record if r not in RECORDABLE]
    if bad:
        raise ValueError(f"cannot record {bad}; choose from {RECORDABLE}")
    if angle not in ("true_tip_angle", "true_hub_angle", "hub_angle"):
        raise ValueError(f"angle must be true_tip_angle, true_hub_angle or hub_angle: {angle!r}")
    su = _setup(s)
    groups, protos = _groups(su, s, points, su.delay_s)
    refs = _references(su, s, protos)
    n = len(points)
    lim = limits or SafetyLimits(torque_limit_nm=su.truth.params.torque_limit)
    res = BatchResult(
        t=np.arange(su.steps) * su.dt,
        metrics={m: np.full(n, np.nan) for m in METRICS},
        mode=np.zeros(n, dtype=np.int8),
        reason=["run complete"] * n,
        fault_time_s=np.full(n, np.nan),
        signals={r: np.empty((su.steps, n)) for r in record},
        meta={"delay_s": su.delay_s, "dt": su.dt, "steps": su.steps, "groups": len(groups),
              "angle": angle, "supervised": supervise},
    )  # fmt: skip
    done = [0]
    total = su.steps * len(groups)

    def tick(k: int) -> None:
        done[0] += 1
        if progress is not None and (done[0] % max(1, total // 20) == 0 or done[0] == total):
            progress(done[0] / total)

    with threadpool_limits(limits=blas_threads, user_api="blas"):
        for idx, parts in groups:
            _run_group(su, parts, idx, refs, res, record, supervise, angle, lim, tick)
    return res


def _run_group(su: _Setup, P: LoopParts, idx: npt.NDArray[np.int64], refs: FloatArray,
               res: BatchResult, record: Sequence[str], supervise: bool, angle: str,
               lim: SafetyLimits, tick: Callable[[int], None]) -> None:  # fmt: skip
    """The hot loop: one matrix product and a few elementwise passes per step.

    Buffer rows: [X (w) | outputs (4) | θ | θ_d | θ̇_d | θ̈_d | I | τ]; the product writes the
    next X and its outputs in place into the other buffer."""
    n = idx.size
    w = P.F.shape[0]
    n_out = P.out.shape[0]
    i_th = w + n_out
    i_r, i_rd, i_ra, i_int, i_tau = i_th + 1, i_th + 2, i_th + 3, i_th + 4, i_th + 5
    R = i_tau + 1
    Fe = np.zeros((w + n_out, R))
    Fe[:w, :w] = P.F
    Fe[:w, i_th] = P.f_theta
    Fe[:w, i_tau] = P.f_tau
    Fe[:w, i_r] = P.f_ref
    Fe[w:, :] = P.out @ Fe[:w, :]  # outputs of the next X
    rows = P.rows
    # per-point torque row over the buffer's first i_tau rows
    Wt = np.zeros((i_tau, n))
    Wt[:w] = P.W.T
    Wt[i_th] = P.w_theta
    Wt[i_r] = P.w_ref
    Wt[i_rd] = rows.k_rate
    Wt[i_ra] = rows.k_acc
    has_int = rows.k_int is not None and bool(np.any(rows.k_int != 0))
    if has_int:
        Wt[i_int] = -rows.k_int
        zone = rows.zone
        th_row = np.zeros(i_tau)
        th_row[:w] = P.theta_hat
        th_row[i_th] = P.theta_hat_theta
    cur, nxt = np.zeros((R, n)), np.zeros((R, n))
    steps, dt = su.steps, su.dt
    p = su.truth.params
    res_enc = Encoder(p.encoder_counts_per_rev).resolution
    tlim = float(p.torque_limit)
    live = np.ones(n, dtype=bool)
    kind = su.spec.reference.kind
    tracker = None
    if kind in STEP_KINDS:
        r = su.spec.reference
        target = r.offset + float(r.amplitude)
        if target != r.offset:
            tracker = _StepTracker(n, steps, dt, target, r.offset, r.start)
    ang_row = {"true_tip_angle": w + 1, "true_hub_angle": w, "hub_angle": i_th}[angle]
    peak_tip = np.zeros(n)
    peak_tau = np.zeros(n)
    sum_sq = np.zeros(n)
    n_sat = np.zeros(n)
    n_live = np.zeros(n)
    watch = _Watch(n, dt, lim) if supervise else None
    fault_k = np.full(n, -1, dtype=np.int64)
    reasons: dict[int, str] = {}
    logs = {r: res.signals[r] for r in record}
    cols = idx
    tmp = np.empty(n)
    absbuf = np.empty(n)
    all_live = True
    for k in range(steps):
        # the encoder: floor(θ/res + 1e-9)·res, as the fast engine computes it
        np.divide(cur[0], res_enc, out=tmp)
        tmp += 1e-9
        np.floor(tmp, out=tmp)
        th = np.multiply(tmp, res_enc, out=cur[i_th])
        cur[i_r], cur[i_rd], cur[i_ra] = refs[0, k], refs[1, k], refs[2, k]
        wanted = np.einsum("ij,ij->j", Wt, cur[:i_tau])
        tau = np.clip(wanted, -tlim, tlim, out=cur[i_tau])
        if not np.isfinite(tau.sum()):
            tau[~np.isfinite(tau)] = 0.0
        if has_int:
            err = th_row @ cur[:i_tau] - refs[0, k]
            ok = (np.abs(err) < zone) & ((tau == wanted) | ((err > 0) == (wanted > 0)))
            cur_int = cur[i_int] + np.where(ok, dt * err, 0.0)
        if watch is not None:
            hub_bad = np.abs(th) > lim.hub_angle_limit_rad
            tip_bad = np.abs(cur[w + 3]) > lim.tip_deflection_limit_m
            nan_bad = ~np.isfinite(wanted)
            bad = live & (hub_bad | tip_bad | nan_bad)
            if np.any(bad):
                for j in np.nonzero(bad)[0]:
                    if hub_bad[j]:
                        reasons[j] = (f"hub angle {th[j]:.3f} rad beyond "
                                      f"±{lim.hub_angle_limit_rad} rad")  # fmt: skip
                    elif tip_bad[j]:
                        reasons[j] = (f"tip deflection {cur[w + 3, j]:.3f} m beyond "
                                      f"±{lim.tip_deflection_limit_m} m")  # fmt: skip
                    else:
                        reasons[j] = "controller returned a non-finite torque"
                    fault_k[j] = k
                live &= ~bad
                all_live = False
            if not all_live:
                tau *= live  # a faulted point gets zero torque from its fault on
            # the detector sees what the controller asked for (clipped inside observer laws)
            osc, chat = watch.osc(np.where(np.isfinite(wanted), wanted, 0.0), tau,
                                  float(refs[0, k]), float(refs[1, k]))  # fmt: skip
            load = watch.heat(tau)
            trip = live & (osc | chat | (load >= 1.0))
            div = None
            if watch.div is not None:
                error = refs[0, k] - th
                div_trip, div_grow, div_slope, div_span = watch.div.update(
                    error, watch._y, float(refs[0, k]), np.abs(error)
                )
                div = live & div_trip & ~osc & ~chat
                trip |= div
            if np.any(trip):
                for j in np.nonzero(trip)[0]:
                    if osc[j] or chat[j]:
                        reasons[j] = watch.window_reason(int(j), bool(chat[j] and not osc[j]))
                    elif div is not None and div[j]:
                        reasons[j] = watch.div.reason(
                            int(j), float(error[j]), float(div_slope[j]), float(div_span[j]),
                            bool(div_grow[j]),
                        )
                    else:
                        reasons[j] = (
                            f"motor I²t thermal limit: load {load[j]:.2f} (rms torque over "
                            f"{lim.thermal_time_constant_s:g} s above "
                            f"{lim.thermal_continuous_torque_nm:g} N·m)"
                        )
                    fault_k[j] = k
                live &= ~trip
                all_live = False
        # metrics of this sample (a faulted point's last one is its fault cycle: excluded)
        if all_live:
            np.maximum(peak_tip, np.abs(cur[w + 2], out=absbuf), out=peak_tip)
            np.maximum(peak_tau, np.abs(tau, out=absbuf), out=peak_tau)
            sum_sq += tau * tau
            n_sat += np.abs(wanted) >= tlim
            n_live += 1.0
        else:
            np.maximum(peak_tip, np.where(live, np.abs(cur[w + 2]), 0.0), out=peak_tip)
            np.maximum(peak_tau, np.where(live, np.abs(tau), 0.0), out=peak_tau)
            sum_sq += np.where(live, tau * tau, 0.0)
            n_sat += live & (np.abs(wanted) >= tlim)
            n_live += live
        if tracker is not None:
            tracker.update(k, cur[ang_row], live, all_live)
        for r, arr in logs.items():
            arr[k, cols] = _signal(r, cur, w, i_th, i_r, i_tau, wanted)
        np.matmul(Fe, cur, out=nxt[: w + n_out])
        if has_int:
            nxt[i_int] = cur_int
        cur, nxt = nxt, cur
        tick(k)
    m = res.metrics
    safe = np.maximum(n_live, 1)
    m["peak_tip_deflection_m"][idx] = peak_tip
    m["peak_torque_nm"][idx] = peak_tau
    m["torque_rms_nm"][idx] = np.sqrt(sum_sq / safe)
    m["saturation_fraction"][idx] = n_sat / safe
    m["duration_s"][idx] = np.round(n_live * dt, 9)
    if tracker is not None:
        for name, v in tracker.finish(steps).items():
            v = v.copy()
            v[fault_k >= 0] = np.nan  # a faulted run did not settle
            m[name][idx] = v
    for j, why in reasons.items():
        g = int(idx[j])
        res.mode[g] = FAULT
        res.reason[g] = why
        res.fault_time_s[g] = fault_k[j] * dt


def _signal(name: str, cur: FloatArray, w: int, i_th: int, i_r: int, i_tau: int,
            wanted: FloatArray) -> FloatArray:  # fmt: skip
    if name == "torque":
        return cur[i_tau]
    if name == "torque_requested":
        return wanted
    if name == "hub_angle":
        return cur[i_th]
    if name == "reference":
        return cur[i_r]
    return cur[w + _OUTPUTS.index(name)]
