"""Input shaping (ZV and ZVD) as a reference prefilter.

An input shaper is a short train of impulses (tⱼ, Aⱼ), ΣAⱼ = 1, convolved with the reference:
r_s(t) = Σⱼ Aⱼ r(t − tⱼ). Tuned to a mode of natural frequency ω [rad/s] and damping ratio ζ,
the impulses' vibrations cancel, so a move ends without residual oscillation of that mode.
With K = exp(−ζπ/√(1−ζ²)) and the damped half period T/2 = π/(ω√(1−ζ²)):

- ZV:  A = (1, K)/(1+K),             t = (0, T/2)          — exact at the design point;
- ZVD: A = (1, 2K, K²)/(1+K)²,       t = (0, T/2, T)       — zero slope in ω too, so it stays
  good within about ±20 % of frequency error, at the price of one more half period of delay.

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

from .controllers.base import Controller
from .margins import closed_loop_mode
from .model import FlexLinkModel

__all__ = [
    "Shaper",
    "ShaperKind",
    "SHAPER_KINDS",
    "zv_shaper",
    "zvd_shaper",
    "design_shaper",
    "first_system_mode",
    "shaper_from_model",
]

FloatArray = npt.NDArray[np.float64]
#: Shaper kinds a reference spec may name ("none": no shaper). The one list of them.
ShaperKind = Literal["none", "zv", "zvd"]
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


def design_shaper(kind: ShaperKind, omega: float, zeta: float = 0.0) -> Shaper:
    """A ZV or ZVD shaper by name ("none" has no impulse train and is refused here)."""
    if kind == "zv":
        return zv_shaper(omega, zeta)
    if kind == "zvd":
        return zvd_shaper(omega, zeta)
    raise ValueError(f"shaper kind must be 'zv' or 'zvd', got {kind!r}")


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
