"""A steady-state Kalman filter on the sampled design model with the rig's transport delay.

Shared by every model-based controller (``lqr``, and the observer option of ``strain_feedback``
and ``passivity_pid``). Design (``DelayObserver.__init__``, not on the real-time path):

- plant: ZOH discretisation of ṡ = A s + B τ at the period dt, s = (θ, q, θ̇, q̇) on the design
  model (3 modes by default), with a known transport delay d = (n + f)·dt, 0 ≤ f < 1. The
  command u[k] written at t_k acts from t_k + d, so over one period
      s[k+1] = Φ s[k] + Γ_late·u[k−n] + Γ_early·u[k−n−1],
      Γ_late = Γ((1−f)dt),  Γ_early = e^{A(1−f)dt}·Γ(f·dt),   Γ(h) = ∫₀ʰ e^{Aσ}dσ B,
  exact for any delay (f = 0: Γ_late = Γ(dt), no Γ_early). The commands still in flight,
  u[k−1] … u[k−N] with N = ⌈d/dt⌉, are the delay line; they are known, so the filter gain is
  the steady-state Kalman gain of (Φ, C) (the line needs no correction);
- measurements: encoder angle and gauge strains, C = [hub_angle; strain] rows, noise σ_θ
  (default one count/√12) and σ_ε per gauge; process noise from an input-torque disturbance σ_τ
  plus a modal-velocity noise σ_q̇ (as in the LQR's filter, whose code this replaces);
- prediction to the instant the torque lands: after the correction ŝ[k|k], the state at
  t_k + d is  ŝ_land = e^{Ad}·ŝ + Σⱼ e^{A(j−1)dt}·Γ(lenⱼ)·u[k−j],  lenⱼ = clip(d − (j−1)dt, 0, dt).
  A law fed with ŝ_land acts on the state its torque will meet, which is what makes the
  paper's laws survive a delay (the loop's phase lag from the delay is removed for the modelled
  modes; only the unmodelled ones still see it).

Time is measured: ``correct`` takes the reading's timestamp. A nominal interval (within 1 % of
dt) uses the cached matrices. A longer one (a stall: the rig held the last command) is
propagated in whole periods with the held command plus an exact remainder step, so the filter
does not read a stall as motion.

Real-time path: ``correct(m)`` (one product [I−LC | L]·[x̄; y]), ``land()`` (one product),
``commit(τ)`` (one product and a shift of the delay line); no allocation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
import scipy.linalg
from pydantic import Field

from ..model import FlexLinkModel
from ..plant import discretize, split_gammas
from ..signals import Measurement
from .base import Gains

__all__ = [
    "ObserverGains",
    "ObserverNoise",
    "ObserverState",
    "DelayObserver",
    "build_observer",
    "delay_split",
    "held_input_matrices",
]

FloatArray = npt.NDArray[np.float64]

#: A reading interval within this fraction of dt counts as nominal.
_NOMINAL = 0.01
#: Remainders of a non-nominal interval are tabulated in steps of dt/(2·_REST_BINS).
_REST_BINS = 32
#: Longest stall [periods] propagated step by step (about 3 µs each); a longer gap restarts
#: the filter from the reading (a device's watchdog zeroes its output after 50 ms anyway, and
#: the supervisor faults a stall long before this).
_MAX_STALL = 1000


@dataclass(frozen=True)
class ObserverNoise:
    """Noise levels of the Kalman design (SI). Defaults: those of the LQR's filter."""

    torque_noise: float = 0.05  # [N m] input torque disturbance
    modal_noise: float = 1e-3  # [m/s] per step on the modal rates
    encoder_noise: float | None = None  # [rad]; None: one count/sqrt(12)
    strain_noise: float = 1e-5  # [-] per gauge; stands for the unmodelled modes, not the ADC


def delay_split(delay_s: float, dt: float) -> tuple[int, float]:
    """(n, f): delay = (n + f)·dt with n whole periods and 0 ≤ f < 1 (f snapped to 0 near 0/1)."""
    if not (math.isfinite(delay_s) and delay_s >= 0):
        raise ValueError(f"delay_s must be finite and >= 0 s, got {delay_s}")
    x = delay_s / dt
    n = math.floor(x + 1e-9)
    f = x - n
    return n, (0.0 if f < 1e-9 else f)


def held_input_matrices(
    A: FloatArray, B: FloatArray, dt: float, delay_s: float
) -> tuple[FloatArray, list[FloatArray]]:
    """Φ and the input columns G_i of s[k+1] = Φ s[k] + Σᵢ G_i u[k−i], i = 0..N, for a delay.

    The exact sampled plant under a transport delay of any length (see the module docstring).
    """
    n, f = delay_split(delay_s, dt)
    Phi, Gam = discretize(A, B, dt)
    size = n + (1 if f > 0 else 0) + 1
    G = [np.zeros(A.shape[0]) for _ in range(size)]
    if f == 0.0:
        G[n] = Gam[:, 0].copy()
    else:
        early, late = split_gammas(A, B, dt, f * dt)  # u[k−n−1] for f·dt, then u[k−n]
        G[n] = late[:, 0].copy()
        G[n + 1] = early[:, 0].copy()
    return Phi, G


class ObserverState:
    """The running estimate of a ``DelayObserver``, kept apart from its design so that a
    redesign (a gain change) continues from it. Arrays are views into two buffers so that each
    real-time step is one matrix product."""

    __slots__ = ("xy", "xbar", "y", "xt", "shat", "line", "land", "t_prev", "t_seen", "primed")

    def __init__(self, ns: int, n_meas: int, n_line: int) -> None:
        self.xy = np.zeros(ns + n_meas)  # [x̄[k|k−1]; y[k]]
        self.xbar = self.xy[:ns]
        self.y = self.xy[ns:]
        self.xt = np.zeros(ns + 1 + n_line)  # [ŝ[k|k]; τ[k]; u[k−1] … u[k−N]]
        self.shat = self.xt[:ns]
        self.line = self.xt[ns + 1 :]
        self.land = np.zeros(ns)
        self.clear()

    def clear(self) -> None:
        self.xy[:] = 0.0
        self.xt[:] = 0.0
        self.land[:] = 0.0
        self.t_prev = math.nan  # [s] the instant x̄ was predicted from (x̄ is for t_prev + dt)
        self.t_seen = math.nan  # [s] timestamp of the last reading corrected with
        self.primed = False

    def __reduce__(self):
        # The views must survive a deep copy and a pickle (the loop copies controller
        # prototypes, LoopProcess ships them to its child): rebuild them, copy the data.
        sizes = (self.xbar.size, self.y.size, self.line.size)
        data = (
            self.xy.copy(),
            self.xt.copy(),
            self.land.copy(),
            self.t_prev,
            self.t_seen,
            self.primed,
        )
        return (_rebuilt_state, (sizes, data))

    def fits(self, obs: DelayObserver) -> bool:
        return (
            self.xbar.size == obs.ns
            and self.y.size == obs.n_meas
            and self.line.size == (obs.n_line)
        )


def _rebuilt_state(sizes: tuple[int, int, int], data: tuple) -> ObserverState:
    st = ObserverState(*sizes)
    xy, xt, land, st.t_prev, st.t_seen, st.primed = data
    st.xy[:], st.xt[:], st.land[:] = xy, xt, land
    return st


class DelayObserver:
    """Kalman filter + delay line + prediction to the torque's landing instant.

    Parameters
    ----------
    model:
        The design model (its modes are what the filter tracks).
    dt:
        Nominal sample period [s].
    delay_s:
        Transport delay of the command [s] (the rig's ``Capabilities.transport_delay_s``).
    noise:
        Kalman design noise levels.
    """

    def __init__(
        self,
        model: FlexLinkModel,
        dt: float,
        delay_s: float = 0.0,
        noise: ObserverNoise | None = None,
    ) -> None:
        noise = noise or ObserverNoise()
        p = model.params
        self.model, self.dt, self.delay_s = model, float(dt), float(delay_s)
        n = model.n_modes
        ns = model.n_states
        A, B = model.A, model.B
        Phi, G = held_input_matrices(A, B, dt, delay_s)
        self.n_line = len(G) - 1  # commands in flight, u[k-1] … u[k-N]
        self.Phi = Phi
        self.G = np.column_stack(G)  # (ns, N+1): columns G_0 … G_N
        _, Gam = discretize(A, B, dt)
        self.Gamma = Gam[:, 0].copy()
        # --- Kalman gain of (Φ, C) --------------------------------------------------------
        C = np.vstack([model.output_matrix("hub_angle"), model.output_matrix("strain")])
        n_meas = C.shape[0]
        enc = (
            noise.encoder_noise
            if noise.encoder_noise is not None
            else p.encoder_resolution / math.sqrt(12)
        )
        Rn = np.diag([enc**2] + [noise.strain_noise**2] * (n_meas - 1))
        Qn = noise.torque_noise**2 * np.outer(self.Gamma, self.Gamma)
        Qn[n + 2 :, n + 2 :] += np.eye(n) * noise.modal_noise**2
        Qn += np.eye(ns) * 1e-16  # keeps the DARE well posed when noises are tiny
        Pf = scipy.linalg.solve_discrete_are(Phi.T, C.T, Qn, Rn)
        self.L = Pf @ C.T @ np.linalg.inv(C @ Pf @ C.T + Rn)
        self.C = C
        self.IminusLC = np.eye(ns) - self.L @ C
        self.n, self.ns, self.n_meas = n, ns, n_meas
        # --- prediction to the landing instant --------------------------------------------
        N = self.n_line
        land = np.zeros((ns, ns + 1 + N))  # over [ŝ | τ | line]; τ (u[k]) has not landed
        land[:, :ns] = scipy.linalg.expm(A * delay_s)
        for j in range(1, N + 1):
            length = min(dt, max(0.0, delay_s - (j - 1) * dt))
            if length > 0:
                ahead = scipy.linalg.expm(A * (j - 1) * dt)
                land[:, ns + j] = ahead @ discretize(A, B, length)[1][:, 0]
        self._land_mat = land[:, : ns + 1 + N]
        self._corr_mat = np.hstack([self.IminusLC, self.L])
        self._pred_mat = np.hstack([Phi, self.G])  # over [ŝ | τ | line]
        self._A, self._B = A, B
        # Exact steps over a remainder r ∈ [−dt/2, dt/2] of a late or early reading (device
        # clocks jitter every cycle), tabulated so the real-time path never calls expm.
        delta = dt / (2 * _REST_BINS)
        Phi_d, Gam_d = discretize(A, B, delta)
        Phi_back = np.linalg.inv(Phi_d)  # e^{−Aδ}
        fwd = [(np.eye(ns), np.zeros(ns))]
        back = [(np.eye(ns), np.zeros(ns))]
        for _ in range(_REST_BINS):  # Φ(kδ) = Φ(δ)Φ((k−1)δ), Γ(kδ) = Φ(δ)Γ((k−1)δ) + Γ(δ)
            P, g = fwd[-1]
            fwd.append((Phi_d @ P, Phi_d @ g + Gam_d[:, 0]))
            back.append((Phi_back @ back[-1][0], np.zeros(ns)))
        for k in range(1, _REST_BINS + 1):  # a step back: s(t−r) = Φ(−r)(s(t) − Γ(r)u)
            back[k] = (back[k][0], -back[k][0] @ fwd[k][1])
        # index k + _REST_BINS for k·δ, k ∈ [−B, B]; each [Φ(kδ) | Γ(kδ)] acting on [x; u]
        self._rest_steps = [np.column_stack([P, g]) for P, g in back[:0:-1] + fwd]
        self._xu = np.zeros(ns + 1)  # [x̄; held command], the remainder step's operand
        self._strain_pinv = np.linalg.pinv(C[1:, 1 : n + 1])  # q from strains, for priming
        self.reset()

    # --- state ---------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the estimate (in place: a redesign sharing this state sees it too)."""
        st = getattr(self, "state", None)
        if st is None or not st.fits(self):
            self.state = ObserverState(self.ns, self.n_meas, self.n_line)
        else:
            st.clear()

    def adopt_state(self, other: DelayObserver | None) -> None:
        """Share ``other``'s running state (a gain change redesigns the filter, not its
        estimate); ignored when the sizes differ."""
        if other is not None and other.state.fits(self):
            self.state = other.state

    @property
    def primed(self) -> bool:
        return self.state.primed

    def prime(self, m: Measurement, rates: bool = False, torque: float = 0.0) -> None:
        """Start at the measured angle and gauge-decoupled q (and, if asked, the estimator's
        rates), with ``torque`` [N m] in the whole delay line (what the rig is applying)."""
        n, st = self.n, self.state
        x = st.xbar
        x[:] = 0.0
        x[0] = m.hub_angle
        x[1 : n + 1] = self._strain_pinv @ np.asarray(m.strains, dtype=float)[: self.n_meas - 1]
        if rates:
            x[n + 1] = m.hub_rate
            x[n + 2 :] = np.asarray(m.modal_rate, dtype=float)[:n]
        st.line[:] = torque
        st.xt[self.ns] = torque
        st.t_prev = m.t - self.dt
        st.primed = True

    @property
    def estimate(self) -> FloatArray:
        """The corrected state ŝ[k|k] = (θ, q, θ̇, q̇) (a copy)."""
        return self.state.shat.copy()

    # --- real-time path ------------------------------------------------------------------
    def correct(self, m: Measurement) -> FloatArray:
        """ŝ[k|k] from this reading (a view). Propagates a non-nominal interval first."""
        st = self.state
        if not st.primed:
            self.prime(m)
        dt = self.dt
        if m.t == st.t_seen:
            # The same reading again (a late or lost frame: no fresh sample this period).
            # x̄ is already the prediction for now: use it uncorrected and date it one period
            # on, so the next fresh reading is stepped from the right instant.
            st.t_prev += dt
            st.shat[:] = st.xbar
            return st.shat
        st.t_seen = m.t
        h = m.t - st.t_prev
        st.t_prev = m.t
        if abs(h - dt) > _NOMINAL * dt and h > 0.5 * dt:
            self._propagate_extra(h)
            if not st.primed:
                self.prime(m)
        y = st.y
        y[0] = m.hub_angle
        y[1:] = m.strains[: self.n_meas - 1]
        np.dot(self._corr_mat, st.xy, out=st.shat)
        return st.shat

    def land(self) -> FloatArray:
        """ŝ at the instant this cycle's torque lands (a view; call after ``correct``)."""
        st = self.state
        np.dot(self._land_mat, st.xt, out=st.land)
        return st.land

    def commit(self, torque: float) -> None:
        """Record the torque [N m] actually commanded this cycle and predict the next x̄."""
        st = self.state
        xt = st.xt
        xt[self.ns] = torque
        np.dot(self._pred_mat, xt, out=st.xbar)
        line = st.line
        if line.size:
            line[1:] = line[:-1]
            line[0] = torque

    def _propagate_extra(self, h: float) -> None:
        """x̄ was predicted one period on; the reading came ``h`` [s] after the last one.

        The rig held the last command meanwhile: step whole periods with it (exact for the
        stalls a loaded machine or a serial link produce), then a tabulated exact step over
        what is left (either sign; a jittering device clock takes only this step). No expm on
        the real-time path; a stall's whole periods allocate a little.
        """
        dt, st = self.dt, self.state
        whole = int(round(h / dt))
        if whole > _MAX_STALL:
            st.primed = False  # too long to trust the model: restart from the reading
            return
        held = float(st.xt[self.ns])
        x = st.xbar
        if whole > 1:
            step = np.concatenate([[held], st.line])  # [u this period | commands in flight]
            for _ in range(whole - 1):
                x[:] = self.Phi @ x + self.G @ step
                step[1:] = step[:-1]
                step[0] = held
            st.line[:] = step[1:]
        rest = h - whole * dt
        k = max(-_REST_BINS, min(_REST_BINS, int(round(2 * _REST_BINS * rest / dt))))
        if k:  # the remainder to within dt/(4·_REST_BINS): 8 µs at 1 kHz
            xu = self._xu
            xu[:-1] = x
            xu[-1] = held
            np.dot(self._rest_steps[k + _REST_BINS], xu, out=x)

    # --- linear form ---------------------------------------------------------------------
    def linear_blocks(self) -> dict[str, FloatArray]:
        """Matrices of the filter for the controllers' linear forms.

        Filter state w = (x̄ [ns], line [N]); input y (n_meas); the law's torque τ closes it:
            ŝ = (I−LC)·x̄ + L·y,   ŝ_land = Λ_s ŝ + Λ_l line,
            x̄⁺ = Φ ŝ + G₀ τ + G_l line,   line⁺ = S line + e₁ τ.
        """
        ns, N = self.ns, self.n_line
        shift = np.zeros((N, N))
        if N > 1:
            shift[1:, :-1] = np.eye(N - 1)
        e1 = np.zeros(N)
        if N:
            e1[0] = 1.0
        return {
            "IminusLC": self.IminusLC,
            "L": self.L,
            "land_s": self._land_mat[:, :ns],
            "land_line": self._land_mat[:, ns + 1 :],
            "Phi": self.Phi,
            "G0": self.G[:, 0],
            "G_line": self.G[:, 1:],
            "shift": shift,
            "e1": e1,
        }

    def linear_form(self, inputs: tuple[str, ...]):
        """The filter as a state space (θ, ε…, θ_d, τ) → (ŝ_land, θ_d), state (x̄, line).

        τ (the torque the law commands, last input) drives the prediction; it does not reach
        the outputs at the same instant, so a law in series can close it
        (``linear.close_last_input``). θ_d passes through for the law.
        """
        from .linear import LinearForm

        b = self.linear_blocks()
        ns, N, nm = self.ns, self.n_line, self.n_meas
        nu = nm + 2
        # ŝ = (I−LC)x̄ + L y;  ŝ_land = Λ_s ŝ + Λ_l line
        C = np.zeros((ns + 1, ns + N))
        D = np.zeros((ns + 1, nu))
        C[:ns, :ns] = b["land_s"] @ b["IminusLC"]
        C[:ns, ns:] = b["land_line"]
        D[:ns, :nm] = b["land_s"] @ b["L"]
        D[ns, nm] = 1.0
        # x̄⁺ = Φ ŝ + G₀ τ + G_l line;  line⁺ = S line + e₁ τ
        A = np.zeros((ns + N, ns + N))
        B = np.zeros((ns + N, nu))
        A[:ns, :ns] = b["Phi"] @ b["IminusLC"]
        A[:ns, ns:] = b["G_line"]
        B[:ns, :nm] = b["Phi"] @ b["L"]
        B[:ns, -1] = b["G0"]
        A[ns:, ns:] = b["shift"]
        B[ns:, -1] = b["e1"]
        outs = (*(f"s_{i}" for i in range(ns)), "reference")
        return LinearForm(A, B, C, D, (*inputs, "torque"), outs)

    def closed_law_form(self, law, inputs: tuple[str, ...]):
        """Linear form of a law fed by this filter: ``law`` maps (ŝ_land, θ_d) → τ."""
        from .linear import close_last_input, series

        return close_last_input(series(self.linear_form(inputs), law))


class ObserverGains(Gains):
    """The gain fields of a law that can be fed by a ``DelayObserver`` (a mixin)."""

    estimate: Literal["observer", "filtered"] = Field(
        "observer",
        description="what the law is fed: observer = Kalman filter on encoder and gauges, "
        "predicted over the rig's transport delay to the instant the torque lands (default); "
        "filtered = the estimator's Tustin rate and 3-gauge modal estimate (the paper's "
        "delay-free loop, unstable on a rig with a delay: see the controller's description)",
    )
    observer_torque_noise: float = Field(
        0.005,
        gt=0.0,
        le=100.0,
        description="observer only: input-torque disturbance of the Kalman design [N m]; "
        "larger makes the estimate faster and noisier (0.005: encoder quantisation barely "
        "reaches the torque, widest delay and gain margins measured)",
    )
    observer_strain_noise: float = Field(
        1e-5,
        gt=0.0,
        le=1e-2,
        description="observer only: gauge strain noise of the Kalman design [-]; it stands "
        "for the unmodelled modes: smaller trusts the gauges more (more spill-over of mode 5)",
    )
    observer_encoder_noise_floor: float = Field(
        0.0,
        ge=0.0,
        le=0.1,
        description="observer only: least encoder noise of the Kalman design [rad]; the "
        "design takes max(floor, one count/sqrt(12)), so a finer encoder no longer makes a "
        "faster, less robust filter (0: one count/sqrt(12), the default; 1.5e-3 holds the "
        "issue-24 family for strain feedback, docs/physics.md)",
    )


def build_observer(controller: Any, gains: ObserverGains) -> DelayObserver | None:
    """The observer a law's gains ask for (None: ``estimate="filtered"``), continuing from the
    controller's current one so that a gain change keeps the running estimate."""
    if gains.estimate != "observer":
        return None
    floor = gains.observer_encoder_noise_floor
    counts = controller.model.params.encoder_resolution / math.sqrt(12)
    noise = ObserverNoise(
        torque_noise=gains.observer_torque_noise,
        strain_noise=gains.observer_strain_noise,
        encoder_noise=max(floor, counts) if floor > 0 else None,
    )
    obs = DelayObserver(controller.model, controller.dt, controller.delay_s, noise)
    obs.adopt_state(getattr(controller, "_observer", None))
    return obs
