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
- ``stable_gain_ranges`` / ``stable_delay_ranges_s``: the intervals of gain factor and of
  total delay [s] in which the loop is stable. An unstable loop does not hide its numbers:
  the whole scan (gain 1e-3…100, delay 0…20 ms) is reported, and its margins above are read
  from the interval nearest the operating point (the ``paper`` strain feedback at 1 ms:
  stable for gain factors up to 0.36, so ``gain_margin`` 0.36 < 1 says "cut the torque to a
  third"). A stable loop lists the interval it sits in;
- ``first_flexible_mode``: (ω [rad/s], ζ) of the closed-loop pole pair the reference
  excites most in the tip deflection inside the 8–40 Hz band (by step amplitude, not by
  damping): the mode a reference shaper must cancel (``controlcore.shaping``).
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
    "flexible_modes",
    "FLEX_BAND_HZ",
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
#: [Hz] the band of residual tip vibration: a shaper's target mode lies here, and
#: ``controlcore.shaping.residual_vibration`` measures in it.
FLEX_BAND_HZ = (8.0, 40.0)
#: A pair more damped than this overshoots < 16 %: it does not ring, nothing to shape.
MAX_RINGING_ZETA = 0.5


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
    #: [(lo, hi)] gain factors / total delays [s] with the loop stable (module docstring)
    stable_gain_ranges: tuple[tuple[float, float], ...] = ()
    stable_delay_ranges_s: tuple[tuple[float, float], ...] = ()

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
            "stable_gain_ranges": [[num(a), num(b)] for a, b in self.stable_gain_ranges],
            "stable_delay_ranges_s": [[num(a), num(b)] for a, b in self.stable_delay_ranges_s],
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


def flexible_modes(loop: ClosedLoop) -> list[tuple[float, float, float]]:
    """Every oscillatory closed-loop pair as (ω [rad/s], ζ [-], step amplitude [m/rad]).

    The amplitude is how much tip deflection a unit step of θ_d puts into that pair: the
    step response is y[k] = y_∞ − Σᵢ rᵢ λᵢᵏ/(1 − λᵢ) with rᵢ the residue of θ_d → w(L) at λᵢ,
    so a conjugate pair rings with amplitude 2|rᵢ/(1 − λᵢ)|. It says what the reference
    excites; it does not grow as a pole nears the unit circle (a pair with ζ = 0.0005 and a
    tiny residue stays small). Sorted by amplitude, largest first.
    """
    lam, V = np.linalg.eig(loop.A)
    left = np.linalg.solve(V, loop.B)
    res = (loop.C_tip @ V) * left
    out = []
    for z, r in zip(lam, res, strict=True):
        if z.imag <= 0 or abs(z) == 0 or abs(1.0 - z) < 1e-12:
            continue
        s = np.log(z) / loop.dt
        w = float(abs(s))
        out.append((w, float(-s.real / w), float(2.0 * abs(r / (1.0 - z)))))
    out.sort(key=lambda m: -m[2])
    return out


def _intervals(stable_at, points: FloatArray) -> list[tuple[float, float]]:
    """The stable intervals of an increasing grid, each edge bisected between grid points."""
    ok = [bool(stable_at(float(x))) for x in points]
    out: list[tuple[float, float]] = []
    start = None
    for i, good in enumerate(ok):
        if good and start is None:
            start = float(points[0]) if i == 0 else _edge_up(stable_at, points[i - 1], points[i])
        if not good and start is not None:
            out.append((start, _edge(stable_at, float(points[i - 1]), float(points[i]))))
            start = None
    if start is not None:
        out.append((start, float(points[-1])))
    return out


def _edge_up(stable_at, lo: float, hi: float, iters: int = 16) -> float:
    """Bisect the edge between an unstable ``lo`` and a stable ``hi``; the first stable value."""
    lo, hi = float(lo), float(hi)
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        if stable_at(mid):
            hi = mid
        else:
            lo = mid
    return hi


def _nearest(ranges: list[tuple[float, float]], x: float, log: bool = False):
    """The interval closest to ``x`` (in log distance for gains), or None."""

    def dist(r: tuple[float, float]) -> float:
        lo, hi = r
        if lo <= x <= hi:
            return 0.0
        if log:
            return min(abs(math.log(max(lo, 1e-300) / x)), abs(math.log(hi / x)))
        return min(abs(lo - x), abs(hi - x))

    return min(ranges, key=dist) if ranges else None


def first_flexible_mode(loop: ClosedLoop) -> tuple[float, float] | None:
    """(ω [rad/s], ζ) of the closed-loop pair the reference excites most in the tip response.

    Among the pairs of :func:`flexible_modes` inside the residual-vibration band
    ``FLEX_BAND_HZ`` (8–40 Hz: above the rigid-body motion, below the light high modes that a
    shaper on the first mode cannot touch) that ring (ζ ≤ ``MAX_RINGING_ZETA``), the one
    with the largest step amplitude in the tip deflection. The choice is by what the
    reference puts into the band, not by damping: the least-damped pair is usually a high
    mode with a residue 10³ times smaller. Without a pair in the band: the largest ringing
    pair above ``MIN_FLEX_OMEGA`` and below the Nyquist region.
    """
    lo, hi = (2.0 * math.pi * f for f in FLEX_BAND_HZ)
    ringing = [
        m
        for m in flexible_modes(loop)
        if MIN_FLEX_OMEGA <= m[0] <= 0.8 * math.pi / loop.dt and m[1] <= MAX_RINGING_ZETA
    ]
    in_band = [m for m in ringing if lo <= m[0] <= hi]
    pick = (in_band or ringing or [None])[0]
    return None if pick is None else (pick[0], pick[1])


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
        gain_ranges = [(k_lo, k_hi)]
        delay_ranges = [(d_min, d_max)]
    else:
        # Unstable here: scan the whole range for where it would be stable, and read the
        # margins from the interval nearest the operating point (none found: zeros).
        gain_ranges = _intervals(gain_ok, np.geomspace(1e-3, MAX_GAIN, 97))
        delay_ranges = _intervals(delay_ok, np.arange(0.0, MAX_DELAY_S + 1e-12, 0.5 * dt))
        gain_ranges = [
            (0.0 if lo <= 1.001e-3 else lo, math.inf if hi >= MAX_GAIN * (1 - 1e-9) else hi)
            for lo, hi in gain_ranges
        ]
        delay_ranges = [
            (lo, math.inf if hi >= MAX_DELAY_S - 1e-12 else hi) for lo, hi in delay_ranges
        ]
        near_k = _nearest(gain_ranges, 1.0, log=True)
        near_d = _nearest(delay_ranges, delay_s)
        k_lo, k_hi = near_k if near_k is not None else (0.0, 0.0)
        d_min, d_max = near_d if near_d is not None else (0.0, 0.0)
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
        stable_gain_ranges=tuple((float(a), float(b)) for a, b in gain_ranges),
        stable_delay_ranges_s=tuple((float(a), float(b)) for a, b in delay_ranges),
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
