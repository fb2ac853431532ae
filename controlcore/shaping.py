"""Input shaping (ZV and ZVD) as a reference prefilter.

An input shaper is a short train of impulses (tⱼ, Aⱼ), ΣAⱼ = 1, convolved with the reference:
r_s(t) = Σⱼ Aⱼ r(t − tⱼ). Tuned to a mode of natural frequency ω [rad/s] and damping ratio ζ,
the impulses' vibrations cancel, so a move ends without residual oscillation of that mode.
With K = exp(−ζπ/√(1−ζ²)) and the damped half period T/2 = π/(ω√(1−ζ²)):

- ZV:  A = (1, K)/(1+K),             t = (0, T/2)          — exact at the design point;
- ZVD: A = (1, 2K, K²)/(1+K)²,       t = (0, T/2, T)       — zero slope in ω too, so it stays
  good within about ±20 % of frequency error, at the price of one more half period of delay;
- ZVDD: A = (1, 3K, 3K², K³)/(1+K)³, t = (0, T/2, T, 3T/2) — zero second derivative as well:
  within about ±30 %, one more half period;
- EI (extra insensitive): three impulses over one period, placed so that the residual is
  exactly 0 at two frequencies either side of ω and ``v_tol`` (5 %) at ω itself, which
  widens the band where it stays under 5 % beyond the ZVD's, for the ZVD's delay. Solved
  numerically from those conditions (:func:`ei_shaper`).

:func:`residual_vibration` measures what a shaper is for, the way a control engineer would:
the rms of the tip deflection band-passed to ``FLEX_BAND_HZ`` (8–40 Hz, the closed loop's
flexible band) in a window after the move.

:func:`shaper_from_model` designs, given the controller that will run the move, on the first
flexible mode of that closed loop (``controlcore.margins.closed_loop_mode``: the sampled loop
with the estimator and the rig's delay, the mode the beam really rings at; e.g. 99.7 rad/s,
ζ 0.17 under the default strain feedback, where the hub-free mode is 58.8 rad/s, ζ 0.014).
Without a controller it designs from the model's first flexible mode: by default with the
hub free (the first system mode, ≈ 9.4 Hz on the paper rig: ``model.system_omegas[0]`` with the
damping of the matching eigenvalue of A), or with the hub on a position loop of given stiffness
and damping (:func:`first_system_mode`), or at an explicit ``omega``/``zeta``. Measured on the
paper rig: the laws of this package already damp the beam strongly (joint PD's closed-loop
flexible mode has ζ ≈ 0.16), so shaping their steps changes little; with the hub on a stiff,
lightly damped servo (kp = 30 N·m/rad, kd = 1 N·m·s/rad: mode at 12.9 rad/s, ζ = 0.08) a ZV or
ZVD shaper designed for that loop removes ≈ 97 % of the residual tip vibration of a move.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np
import numpy.typing as npt
from scipy import optimize, signal

from .controllers.base import Controller
from .margins import FLEX_BAND_HZ, closed_loop_mode
from .model import FlexLinkModel

__all__ = [
    "Shaper",
    "ShaperKind",
    "SHAPER_KINDS",
    "zv_shaper",
    "zvd_shaper",
    "zvdd_shaper",
    "ei_shaper",
    "residual_vibration",
    "design_shaper",
    "first_system_mode",
    "shaper_from_model",
]

FloatArray = npt.NDArray[np.float64]
#: Shaper kinds a reference spec may name ("none": no shaper). The one list of them.
ShaperKind = Literal["none", "zv", "zvd", "zvdd", "ei"]
SHAPER_KINDS: tuple[str, ...] = get_args(ShaperKind)


@dataclass(frozen=True)
class Shaper:
    """An impulse train: ``times`` [s] (first 0) and ``amplitudes`` [-] summing to 1."""

    kind: str
    times: tuple[float, ...]
    amplitudes: tuple[float, ...]
    omega: float  # [rad/s] design natural frequency
    zeta: float  # [-] design damping ratio

    def __post_init__(self) -> None:
        if len(self.times) != len(self.amplitudes) or not self.times:
            raise ValueError("times and amplitudes must be non-empty and of equal length")
        if abs(sum(self.amplitudes) - 1.0) > 1e-9:
            raise ValueError(f"amplitudes must sum to 1, got {sum(self.amplitudes)}")

    @property
    def delay(self) -> float:
        """Time the shaper adds to a move [s] (its last impulse)."""
        return float(self.times[-1])

    def residual_vibration(self, omega: float, zeta: float | None = None) -> float:
        """Residual vibration ratio V(ω, ζ) ∈ [0, 1] of a mode (ω [rad/s], ζ) vs one impulse.

        V = e^{−ζω t_last} |Σⱼ Aⱼ e^{(ζω + iω_d) tⱼ}|; 0 means the mode is cancelled.
        """
        z = self.zeta if zeta is None else zeta
        wd = omega * math.sqrt(1.0 - z * z)
        t = np.asarray(self.times)
        a = np.asarray(self.amplitudes)
        s = np.sum(a * np.exp(z * omega * t) * np.exp(1j * wd * t))
        return float(math.exp(-z * omega * t[-1]) * abs(s))


def _check(omega: float, zeta: float) -> tuple[float, float]:
    if not (math.isfinite(omega) and omega > 0):
        raise ValueError(f"omega must be finite and > 0 rad/s, got {omega}")
    if not (math.isfinite(zeta) and 0 <= zeta < 1):
        raise ValueError(f"zeta must be in [0, 1), got {zeta}")
    return float(omega), float(zeta)


def zv_shaper(omega: float, zeta: float = 0.0) -> Shaper:
    """Zero-vibration shaper for a mode at ``omega`` [rad/s] with damping ratio ``zeta``."""
    omega, zeta = _check(omega, zeta)
    root = math.sqrt(1.0 - zeta * zeta)
    k = math.exp(-zeta * math.pi / root)
    half = math.pi / (omega * root)
    return Shaper("zv", (0.0, half), (1.0 / (1.0 + k), k / (1.0 + k)), omega, zeta)


def zvd_shaper(omega: float, zeta: float = 0.0) -> Shaper:
    """Zero-vibration-and-derivative shaper for a mode at ``omega`` [rad/s], damping ``zeta``."""
    omega, zeta = _check(omega, zeta)
    root = math.sqrt(1.0 - zeta * zeta)
    k = math.exp(-zeta * math.pi / root)
    half = math.pi / (omega * root)
    d = (1.0 + k) ** 2
    return Shaper("zvd", (0.0, half, 2.0 * half), (1.0 / d, 2.0 * k / d, k * k / d), omega, zeta)


def zvdd_shaper(omega: float, zeta: float = 0.0) -> Shaper:
    """ZVDD shaper (zero vibration, first and second derivative) for ``omega`` [rad/s]."""
    omega, zeta = _check(omega, zeta)
    root = math.sqrt(1.0 - zeta * zeta)
    k = math.exp(-zeta * math.pi / root)
    half = math.pi / (omega * root)
    d = (1.0 + k) ** 3
    amps = (1.0 / d, 3.0 * k / d, 3.0 * k * k / d, k**3 / d)
    return Shaper("zvdd", (0.0, half, 2.0 * half, 3.0 * half), amps, omega, zeta)


def _three_impulses_with_zeros(omega: float, zeta: float, delta: float) -> FloatArray:
    """(A₂, A₃, t₂, t₃) of a 3-impulse train (A₁ = 1 − A₂ − A₃, t₁ = 0) whose residual vanishes
    at ω(1 − δ) and ω(1 + δ), damping ζ."""
    period = 2.0 * math.pi / (omega * math.sqrt(1.0 - zeta * zeta))
    # Start from the undamped solution with zeros at 1 ± δ: A = (a, 1 − 2a, a) at 0, T/2, T
    # with cos(π(1 − δ)) = −(1 − 2a)/(2a).
    a0 = 1.0 / (2.0 * (1.0 + math.cos(math.pi * delta)))
    guess = np.array([1.0 - 2.0 * a0, a0, 0.5, 1.0])

    def eqs(x: FloatArray) -> FloatArray:
        a2, a3, t2, t3 = x
        a = np.array([1.0 - a2 - a3, a2, a3])
        t = np.array([0.0, t2, t3]) * period
        out = []
        for w in (omega * (1.0 - delta), omega * (1.0 + delta)):
            wd = w * math.sqrt(1.0 - zeta * zeta)
            z = np.sum(a * np.exp(zeta * w * t) * np.exp(1j * wd * t))
            out += [z.real, z.imag]
        return np.array(out)

    sol, _, ok, msg = optimize.fsolve(eqs, guess, full_output=True, xtol=1e-13)
    if ok != 1 or np.max(np.abs(eqs(sol))) > 1e-9:
        raise ValueError(f"EI shaper: no solution at delta={delta:.3f} ({msg})")
    return np.array([sol[0], sol[1], sol[2] * period, sol[3] * period])


def ei_shaper(omega: float, zeta: float = 0.0, v_tol: float = 0.05) -> Shaper:
    """Extra-insensitive shaper for ``omega`` [rad/s], damping ``zeta``: residual exactly 0 at
    two frequencies ω(1 ± δ) and ``v_tol`` at ω, δ found by root search (undamped, 5 %:
    δ = 0.140, the textbook EI)."""
    omega, zeta = _check(omega, zeta)
    if not 0.0 < v_tol < 0.2:
        raise ValueError(f"v_tol must be in (0, 0.2), got {v_tol}")

    def make(delta: float) -> Shaper:
        a2, a3, t2, t3 = _three_impulses_with_zeros(omega, zeta, delta)
        amps = (float(1.0 - a2 - a3), float(a2), float(a3))
        return Shaper("ei", (0.0, float(t2), float(t3)), amps, omega, zeta)

    delta = optimize.brentq(
        lambda d: make(d).residual_vibration(omega, zeta) - v_tol, 0.01, 0.3, xtol=1e-12
    )
    shaper = make(delta)
    if min(shaper.amplitudes) <= 0 or not 0 < shaper.times[1] < shaper.times[2]:
        raise ValueError(f"EI shaper: no positive solution at zeta={zeta}")
    return shaper


def design_shaper(kind: ShaperKind, omega: float, zeta: float = 0.0) -> Shaper:
    """A ZV, ZVD, ZVDD or EI shaper by name ("none" has no impulse train: refused here)."""
    makers = {"zv": zv_shaper, "zvd": zvd_shaper, "zvdd": zvdd_shaper, "ei": ei_shaper}
    if kind not in makers:
        raise ValueError(f"shaper kind must be one of {', '.join(makers)}, got {kind!r}")
    return makers[kind](omega, zeta)


def residual_vibration(
    t: npt.ArrayLike,
    tip_deflection: npt.ArrayLike,
    after_s: float,
    window_s: float = 1.5,
    band_hz: tuple[float, float] = FLEX_BAND_HZ,
) -> float:
    """Residual vibration [m]: rms of the tip deflection band-passed to ``band_hz`` over
    [``after_s``, ``after_s`` + ``window_s``) [s].

    The band-pass is a 4th-order Butterworth run forwards and backwards over the whole record
    (zero phase: the ringing is not shifted in time). ``after_s`` is when the move ends;
    comparing shapers, give every run the same instant (the end of the slowest shaped move),
    so none is credited with the decay of a window that starts later.
    """
    t = np.asarray(t, dtype=float)
    y = np.asarray(tip_deflection, dtype=float)
    if t.shape != y.shape or t.size < 16:
        raise ValueError("t and tip_deflection must be equal-length records of >= 16 samples")
    dt = float(np.median(np.diff(t)))
    sos = signal.butter(4, band_hz, btype="bandpass", fs=1.0 / dt, output="sos")
    band = signal.sosfiltfilt(sos, y)
    sel = (t >= after_s - 1e-9) & (t < after_s + window_s - 1e-9)
    if not np.any(sel):
        raise ValueError(f"no samples in [{after_s}, {after_s + window_s}) s")
    return float(np.sqrt(np.mean(band[sel] ** 2)))


def first_system_mode(
    model: FlexLinkModel, *, hub_stiffness: float = 0.0, hub_damping: float = 0.0
) -> tuple[float, float]:
    """(ω [rad/s], ζ) of the model's first flexible mode.

    With the defaults the hub is free and this is the first system mode,
    ``model.system_omegas[0]`` (with the damping of hub friction and the modal ζ). With a hub
    position loop τ = −k·θ − c·θ̇ (``hub_stiffness`` k [N·m/rad], ``hub_damping`` c [N·m·s/rad],
    e.g. a joint PD's kp and kd) it is the lowest mode of A − B[k, c] that is a beam mode
    rather than the loop's own rigid-body pair: its eigenvector's tip deflection exceeds half
    the rigid-body tip motion (R+L)·θ, and ζ < 0.5. As k grows the mode moves from the system
    mode towards the clamped-free ω₁ and keeps little damping, which is when shaping pays off.
    """
    if not (math.isfinite(hub_stiffness) and hub_stiffness >= 0):
        raise ValueError(f"hub_stiffness must be finite and >= 0, got {hub_stiffness}")
    if not (math.isfinite(hub_damping) and hub_damping >= 0):
        raise ValueError(f"hub_damping must be finite and >= 0, got {hub_damping}")
    K = np.zeros((1, model.n_states))
    K[0, 0] = hub_stiffness
    K[0, model.n_modes + 1] = hub_damping
    ev, vecs = np.linalg.eig(model.A - model.B @ K)
    tip = model.output_matrix("tip_deflection")[0]
    arm = model.params.hub_radius + model.params.beam_length
    candidates = []
    for i in np.argsort(np.abs(ev)):
        lam = ev[i]
        if lam.imag <= 0:
            continue
        zeta = -lam.real / abs(lam)
        v = vecs[:, i]
        if zeta < 0.5 and abs(tip @ v) > 0.5 * arm * abs(v[0]):
            return float(abs(lam)), float(min(max(zeta, 0.0), 0.99))
        candidates.append((zeta, lam))
    if not candidates:
        raise ValueError("the model has no oscillatory mode")
    zeta, lam = min(candidates, key=lambda c: c[0])
    return float(abs(lam)), float(min(max(zeta, 0.0), 0.99))


def shaper_from_model(
    model: FlexLinkModel | None,
    kind: ShaperKind,
    *,
    omega: float | None = None,
    zeta: float | None = None,
    hub_stiffness: float = 0.0,
    hub_damping: float = 0.0,
    controller: Controller | None = None,
    rate_hz: float = 1000.0,
    delay_s: float = 0.0,
) -> Shaper:
    """A shaper for the first flexible mode of the loop that will run the move.

    ``omega`` [rad/s] and ``zeta`` override the design values. With ``controller`` (built for
    ``rate_hz`` [Hz], on a rig with transport delay ``delay_s`` [s]) the mode is the active
    closed loop's (:func:`controlcore.margins.closed_loop_mode`, with ``model`` as the plant:
    give the rig's truth model); without one it is the model's (see
    :func:`first_system_mode`; ``hub_stiffness``/``hub_damping`` describe a hub position loop,
    default hub free). ``model`` defaults to the paper rig with 3 modes.
    """
    if omega is None or zeta is None:
        if model is None:
            model = FlexLinkModel()
        mode = None
        if controller is not None:
            mode = closed_loop_mode(model, controller, rate_hz, delay_s)
        if mode is None:
            mode = first_system_mode(model, hub_stiffness=hub_stiffness, hub_damping=hub_damping)
        w0, z0 = mode
        omega = w0 if omega is None else omega
        zeta = min(max(z0, 0.0), 0.99) if zeta is None else zeta
    return design_shaper(kind, omega, zeta)
