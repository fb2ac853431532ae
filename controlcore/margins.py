"""Stability margins of the sampled closed loop: what "stable" means for the shipped loop.

The loop analysed is the one that runs (PHYSICS.md §9): the truth plant (5 modes by default:
the controller's 3-mode design does not see modes 4 and 5) sampled with a zero-order hold and
a transport delay of any length (fractional delays exact: the period is split at the instant
the command lands), its encoder and gauge outputs, and the controller's ``linear_form()`` (its
estimator, rate filters, integrators and the law, linearised about a set-point: no saturation,
no quantisation). Closed loop, one period per step:

    s⁺ = Φ s + Σᵢ Gᵢ u[k−i],   y = C s = (θ, ε₁..ε_m),   z⁺ = A_c z + B_c y,   τ = C_c z + D_c y

Read from its eigenvalues λ:
- ``spectral_radius`` max|λ| (< 1: the linear loop is stable);
- ``delay_margin_s``: the largest total transport delay [s] with the loop still stable, the
  controller unchanged (its own delay compensation stays at its design value); compare it with
  the rig's delay. ``min_delay_s`` is the smallest (a delay-compensating design can also fail
  when the rig is faster than it assumes);
- ``gain_margin``: the largest factor on the commanded torque with the loop stable
  (``gain_margin_low`` the smallest), the classical gain margin of the sampled loop;
- ``first_flexible_mode``: (ω [rad/s], ζ) of the closed-loop pole pair that dominates the
  reference → tip-deflection response above the rigid-body band: the mode a reference shaper
  must cancel (``controlcore.shaping``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from .controllers.base import Controller
from .controllers.linear import LinearForm
from .controllers.observer import held_input_matrices
from .estimation import Estimator
from .model import FlexLinkModel

__all__ = [
    "Margins",
    "margins",
    "closed_loop",
    "closed_loop_mode",
    "first_flexible_mode",
    "spectral_radius",
]

FloatArray = npt.NDArray[np.float64]
ComplexArray = npt.NDArray[np.complex128]

#: Delays scanned up to this [s]; a loop stable up to here reports it as its margin.
MAX_DELAY_S = 0.02
#: Gains scanned up to this factor.
MAX_GAIN = 100.0
#: Below this frequency [rad/s] a closed-loop pole counts as rigid-body, not flexible.
MIN_FLEX_OMEGA = 20.0


@dataclass(frozen=True)
class ClosedLoop:
    """The sampled closed loop x⁺ = A x + B θ_d; outputs tip deflection [m] and torque [N m]."""

    A: FloatArray
    B: FloatArray
    C_tip: FloatArray
    C_torque: FloatArray
    dt: float

    def eigenvalues(self) -> ComplexArray:
        return np.linalg.eigvals(self.A)


@dataclass(frozen=True)
class Margins:
    """Margins of one controller on one rig (see the module docstring)."""

    rate_hz: float
    delay_s: float
    spectral_radius: float
    stable: bool
    delay_margin_s: float
    min_delay_s: float
    gain_margin: float
    gain_margin_low: float
    first_flexible_mode: tuple[float, float] | None  # (omega [rad/s], zeta [-])
    eigenvalues: ComplexArray = field(repr=False)

    def to_dict(self) -> dict:
        """JSON-ready (eigenvalues as [re, im] pairs; inf as None)."""

        def num(v: float) -> float | None:
            return float(v) if math.isfinite(v) else None

        mode = self.first_flexible_mode
        return {
            "rate_hz": self.rate_hz,
            "delay_s": self.delay_s,
            "spectral_radius": self.spectral_radius,
            "stable": self.stable,
            "delay_margin_s": num(self.delay_margin_s),
            "min_delay_s": self.min_delay_s,
            "gain_margin": num(self.gain_margin),
            "gain_margin_low": self.gain_margin_low,
            "first_flexible_mode": None
            if mode is None
            else {"omega_rad_s": mode[0], "zeta": mode[1], "frequency_hz": mode[0] / (2 * math.pi)},
            "eigenvalues": [[float(z.real), float(z.imag)] for z in self.eigenvalues],
        }


def closed_loop(
    plant: FlexLinkModel,
    form: LinearForm,
    dt: float,
    delay_s: float,
    gain: float = 1.0,
    held: tuple[FloatArray, list[FloatArray]] | None = None,
) -> ClosedLoop:
    """Assemble the sampled loop of ``plant`` with delay ``delay_s`` [s] and a controller form.

    ``gain`` scales the commanded torque (for the gain margin). State (s, u[k−1..k−N], z).
    ``held``: the plant's ``held_input_matrices`` for this delay, if already computed.
    """
    Phi, G = held if held is not None else held_input_matrices(plant.A, plant.B, dt, delay_s)
    nt, N = plant.n_states, len(G) - 1
    Cy = np.vstack([plant.output_matrix("hub_angle"), plant.output_matrix("strain")])
    ny = Cy.shape[0]
    if form.B.shape[1] != ny + 1:
        raise ValueError("the controller's gauges differ from the plant's")
    nz = form.n_states
    Ac, Bc, Cc, Dc = form.A, form.B, form.C[0], form.D[0]
    n = nt + N + nz
    A = np.zeros((n, n))
    # τ = gain·(C_c z + D_y C s + D_r θ_d), as a row over x = (s, line, z)
    tau = np.zeros(n)
    tau[:nt] = Dc[:ny] @ Cy
    tau[nt + N :] = Cc
    tau *= gain
    tau_r = gain * Dc[ny]
    A[:nt, :nt] = Phi
    for i in range(1, N + 1):
        A[:nt, nt + i - 1] = G[i]
    if N:
        A[nt + 1 : nt + N, nt : nt + N - 1] = np.eye(N - 1)
    A[nt + N :, :nt] = Bc[:, :ny] @ Cy
    A[nt + N :, nt + N :] = Ac
    # the torque enters the plant (G₀) and the head of the delay line
    tau_in = np.zeros(n)
    tau_in[:nt] = G[0]
    if N:
        tau_in[nt] = 1.0
    A += np.outer(tau_in, tau)
    B = tau_in * tau_r
    B[nt + N :] += Bc[:, ny]
    C_tip = np.zeros(n)
    C_tip[:nt] = plant.output_matrix("tip_deflection")[0]
    return ClosedLoop(A, B, C_tip, tau, dt)


def spectral_radius(A: FloatArray) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(A)))) if A.size else 0.0


def _rho(plant, form, dt, delay_s, gain=1.0, held=None) -> float:
    return spectral_radius(closed_loop(plant, form, dt, delay_s, gain, held).A)


def _edge(stable_at, lo: float, hi: float, iters: int = 16) -> float:
    """Bisect the stability edge between a stable ``lo`` and an unstable ``hi``."""
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        if stable_at(mid):
            lo = mid
        else:
            hi = mid
    return lo


def _scan(stable_at, start: float, points: npt.ArrayLike) -> float:
    """Walk ``points`` away from a stable ``start``; the last stable value before the edge."""
    prev = start
    for x in points:
        if not stable_at(x):
            return _edge(stable_at, prev, float(x))
        prev = float(x)
    return prev


def first_flexible_mode(loop: ClosedLoop) -> tuple[float, float] | None:
    """(ω [rad/s], ζ) of the closed-loop pair that dominates θ_d → tip deflection.

    Poles z = e^{s·dt} with Im s > 0 and |s| above ``MIN_FLEX_OMEGA``; each weighed by its
    residue in the reference-to-tip response (observer poles, which the reference barely
    excites, drop out); the heaviest wins.
    """
    lam, V = np.linalg.eig(loop.A)
    left = np.linalg.solve(V, loop.B)
    res = (loop.C_tip @ V) * left
    best, best_w = None, 0.0
    for z, r in zip(lam, res, strict=True):
        if z.imag <= 0 or abs(z) == 0:
            continue
        s = np.log(z) / loop.dt
        w = abs(s)
        zeta = -s.real / w
        if w < MIN_FLEX_OMEGA or w > 0.8 * math.pi / loop.dt or zeta > 0.7:
            continue  # rigid-body band, the Nyquist region, or a filter pole: not a beam mode
        # |residue| scaled to the tip amplitude the pole can carry: r/(1−|z|) ~ area under it
        weight = abs(r) / max(1e-12, 1.0 - min(abs(z), 1.0 - 1e-12))
        if weight > best_w:
            best, best_w = (float(w), float(zeta)), weight
    return best


def margins(
    model: FlexLinkModel,
    controller: Controller,
    rate_hz: float,
    delay_s: float,
    *,
    estimator: Estimator | None = None,
) -> Margins:
    """Margins of ``controller`` on the plant ``model`` at ``rate_hz`` with ``delay_s`` [s].

    ``model`` is the truth (pass a 5-mode model for the rig; the controller keeps its own
    design model). ``estimator``: the loop's, for laws fed by its Measurement (default: the
    default filters at the controller's dt).
    """
    dt = 1.0 / float(rate_hz)
    if not math.isclose(dt, controller.dt, rel_tol=1e-9):
        raise ValueError(f"controller was built for dt={controller.dt} s, rate_hz gives {dt} s")
    if not (math.isfinite(delay_s) and 0 <= delay_s <= MAX_DELAY_S):
        raise ValueError(f"delay_s must be in [0, {MAX_DELAY_S}] s, got {delay_s}")
    form = controller.linear_form(estimator)
    held = held_input_matrices(model.A, model.B, dt, delay_s)
    loop = closed_loop(model, form, dt, delay_s, held=held)
    lam = loop.eigenvalues()
    rho = float(np.max(np.abs(lam)))
    stable = rho < 1.0

    def delay_ok(d: float) -> bool:
        return _rho(model, form, dt, d) < 1.0

    def gain_ok(k: float) -> bool:
        return _rho(model, form, dt, delay_s, k, held) < 1.0

    if stable:
        step = dt
        up = np.arange(delay_s + step, MAX_DELAY_S + 1e-12, step)
        d_max = _scan(delay_ok, delay_s, up)
        down = np.arange(delay_s - step, -1e-12, -step)
        d_min = _scan(delay_ok, delay_s, np.append(down, 0.0)) if delay_s > 0 else 0.0
        k_hi = _scan(gain_ok, 1.0, np.geomspace(1.1, MAX_GAIN, 48))
        k_lo = _scan(gain_ok, 1.0, np.geomspace(0.9, 1e-3, 66))
        if k_lo <= 1.001e-3:
            k_lo = 0.0
        if d_max >= MAX_DELAY_S - 1e-12:
            d_max = math.inf
        if k_hi >= MAX_GAIN * (1 - 1e-9):
            k_hi = math.inf
    else:
        d_max, d_min, k_hi, k_lo = 0.0, delay_s, 0.0, 1.0
    return Margins(
        rate_hz=float(rate_hz),
        delay_s=float(delay_s),
        spectral_radius=rho,
        stable=stable,
        delay_margin_s=float(d_max),
        min_delay_s=float(d_min),
        gain_margin=float(k_hi),
        gain_margin_low=float(k_lo),
        first_flexible_mode=first_flexible_mode(loop),
        eigenvalues=lam,
    )


def closed_loop_mode(
    model: FlexLinkModel,
    controller: Controller,
    rate_hz: float,
    delay_s: float = 0.0,
    *,
    estimator: Estimator | None = None,
) -> tuple[float, float] | None:
    """(ω [rad/s], ζ) of the first flexible mode of the active closed loop, for a shaper.

    The same loop as ``margins`` (without its scans: one eigen-decomposition, a few ms), so a
    reference shaper can be designed on the mode the beam really rings at under this
    controller, not on the hub-free mode.
    """
    dt = 1.0 / float(rate_hz)
    form = controller.linear_form(estimator)
    return first_flexible_mode(closed_loop(model, form, dt, delay_s))
