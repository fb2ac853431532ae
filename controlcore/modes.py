"""Clamped-free Euler–Bernoulli mode shapes, evaluated without cosh/sinh cancellation.

The textbook shape φ(x) = cosh βx − cos βx − σ(sinh βx − sin βx) subtracts two numbers of size
e^{βL}/2 for high modes and loses every digit past mode ~10. Writing the hyperbolic part as
  cosh z − σ sinh z = ½(1−σ)eᶻ + ½(1+σ)e⁻ᶻ,   1 − σ = (sin λ − cos λ − e^{−λ}) / (sinh λ + sin λ)
keeps each term bounded, so 20 modes stay accurate to machine precision.

Shapes are normalised so that φᵢ(L) = (−1)^{i+1} (i = 1, 2, …), as PHYSICS.md §2 fixes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import numpy.typing as npt
from scipy.optimize import brentq

__all__ = ["ClampedFreeModes", "clamped_free_modes", "clamped_free_eigenvalues", "MAX_MODES"]

MAX_MODES = 20
FloatArray = npt.NDArray[np.float64]


@lru_cache(maxsize=8)
def clamped_free_eigenvalues(n: int) -> tuple[float, ...]:
    """Roots λᵢ = βᵢL of 1 + cos λ · cosh λ = 0 for i = 1..n.

    The equation is solved as cos λ + 1/cosh λ = 0, which stays well scaled for large λ.
    """
    if not 1 <= n <= MAX_MODES:
        raise ValueError(f"n_modes must be in [1, {MAX_MODES}], got {n}")

    def f(lam: float) -> float:
        return math.cos(lam) + 1.0 / math.cosh(lam)

    roots = []
    for i in range(1, n + 1):
        guess = (2 * i - 1) * math.pi / 2
        roots.append(brentq(f, guess - 1.0, guess + 1.0, xtol=1e-15, rtol=1e-15, maxiter=200))
    return tuple(roots)


@lru_cache(maxsize=4)
def _leggauss(order: int) -> tuple[FloatArray, FloatArray]:
    return np.polynomial.legendre.leggauss(order)


def _gauss_legendre_panels(length: float, panels: int = 64, order: int = 16):
    """Composite Gauss–Legendre nodes and weights on [0, length]."""
    x, w = _leggauss(order)
    edges = np.linspace(0.0, length, panels + 1)
    half = np.diff(edges) / 2.0
    mid = (edges[:-1] + edges[1:]) / 2.0
    nodes = (mid[:, None] + half[:, None] * x[None, :]).ravel()
    weights = (half[:, None] * w[None, :]).ravel()
    return nodes, weights


@dataclass(frozen=True)
class ClampedFreeModes:
    """The first n clamped-free modes of a uniform beam of length L.

    Attributes are arrays over modes (index 0 is mode 1): ``beta_l`` (βᵢL), ``beta`` (βᵢ, 1/m),
    ``alpha`` (∫φᵢ² dr, m), ``mu`` (∫φᵢ dr, m; the paper's βᵢ and μᵢ), ``gamma`` (∫rφᵢ dr, m²),
    ``tip_slope`` (φᵢ'(L), 1/m) and ``root_curvature`` (φᵢ''(0), 1/m²·m = 1/m for unit tip).
    """

    length: float
    n: int

    def __post_init__(self) -> None:
        if not (math.isfinite(self.length) and self.length > 0):
            raise ValueError(f"length must be finite and > 0, got {self.length}")
        lam = np.array(clamped_free_eigenvalues(self.n))
        object.__setattr__(self, "beta_l", lam)
        object.__setattr__(self, "beta", lam / self.length)
        # 1 - σ and 1 + σ, computed without cancellation.
        one_minus = (np.sin(lam) - np.cos(lam) - np.exp(-lam)) / (np.sinh(lam) + np.sin(lam))
        object.__setattr__(self, "_one_minus_sigma", one_minus)
        object.__setattr__(self, "_one_plus_sigma", 2.0 - one_minus)
        object.__setattr__(self, "_sigma", 1.0 - one_minus)
        # Raw tip value, used to normalise φᵢ(L) = (−1)^{i+1}.
        raw_tip = self._raw(np.array([self.length]), 0)[:, 0]
        sign = np.where(np.arange(self.n) % 2 == 0, 1.0, -1.0)
        object.__setattr__(self, "_scale", sign / raw_tip)
        nodes, weights = _gauss_legendre_panels(self.length)
        phi = self.shape(nodes)
        object.__setattr__(self, "alpha", (phi**2) @ weights)
        object.__setattr__(self, "mu", phi @ weights)
        object.__setattr__(self, "gamma", phi @ (weights * nodes))
        object.__setattr__(self, "tip_slope", self.shape(np.array([self.length]), 1)[:, 0])
        object.__setattr__(self, "root_curvature", self.shape(np.array([0.0]), 2)[:, 0])
        object.__setattr__(self, "root_shear", self.shape(np.array([0.0]), 3)[:, 0])
        for value in vars(self).values():  # shared through clamped_free_modes: read-only
            if isinstance(value, np.ndarray):
                value.flags.writeable = False

    # Annotations for the attributes set in __post_init__ (frozen dataclass).
    beta_l: FloatArray = field(init=False, repr=False)
    beta: FloatArray = field(init=False, repr=False)
    alpha: FloatArray = field(init=False, repr=False)
    mu: FloatArray = field(init=False, repr=False)
    gamma: FloatArray = field(init=False, repr=False)
    tip_slope: FloatArray = field(init=False, repr=False)
    root_curvature: FloatArray = field(init=False, repr=False)
    root_shear: FloatArray = field(init=False, repr=False)

    def _raw(self, r: FloatArray, derivative: int) -> FloatArray:
        """Unnormalised k-th derivative, shape (n, len(r))."""
        beta = self.beta[:, None]
        lam = self.beta_l[:, None]
        z = beta * np.asarray(r, dtype=float)[None, :]
        # ½(1−σ)eᶻ = ½(1−σ)e^{λ}·e^{z−λ}; (1−σ)e^{λ} is O(1) for every mode.
        a = 0.5 * (self._one_minus_sigma[:, None] * np.exp(lam)) * np.exp(z - lam)
        b = 0.5 * self._one_plus_sigma[:, None] * np.exp(-z)
        sigma = self._sigma[:, None]
        c, s = np.cos(z), np.sin(z)
        k = derivative % 4
        if k == 0:
            val = (a + b) - c + sigma * s
        elif k == 1:
            val = (a - b) + s + sigma * c
        elif k == 2:
            val = (a + b) + c - sigma * s
        else:
            val = (a - b) - s - sigma * c
        return val * beta**derivative

    def shape(self, r: npt.ArrayLike, derivative: int = 0) -> FloatArray:
        """φᵢ^{(k)}(r) for every mode, shape (n, len(r)); k = 0..3."""
        if derivative not in (0, 1, 2, 3):
            raise ValueError(f"derivative must be 0, 1, 2 or 3, got {derivative}")
        r_arr = np.atleast_1d(np.asarray(r, dtype=float))
        raw = self._raw(r_arr, derivative)
        scale = getattr(self, "_scale", None)
        return raw if scale is None else raw * scale[:, None]

    def frequencies(self, flexural_rigidity: float, linear_density: float) -> FloatArray:
        """Clamped-free natural frequencies ωᵢ = (βᵢL)²·sqrt(EI/(ρA L⁴)) [rad/s]."""
        return self.beta_l**2 * math.sqrt(flexural_rigidity / (linear_density * self.length**4))

    def curvature_zeros(self, mode: int) -> FloatArray:
        """Positions 0 < r < L where φ_mode''(r) = 0 (mode is 1-based)."""
        if not 1 <= mode <= self.n:
            raise ValueError(f"mode must be in [1, {self.n}], got {mode}")
        grid = np.linspace(0.0, self.length, 4001)
        curv = self.shape(grid, 2)[mode - 1]
        zeros = []
        for k in np.nonzero(np.sign(curv[:-1]) * np.sign(curv[1:]) < 0)[0]:
            lo, hi = grid[k], grid[k + 1]
            zeros.append(brentq(lambda x: self.shape([x], 2)[mode - 1, 0], lo, hi, xtol=1e-14))
        return np.array([z for z in zeros if 0 < z < self.length])


@lru_cache(maxsize=64)
def clamped_free_modes(length: float, n: int) -> ClampedFreeModes:
    """The (immutable) ClampedFreeModes of (length [m], n), built once: a build costs ~0.5 ms,
    and the model, the decoupler and the estimator each need one per simulation."""
    return ClampedFreeModes(length, n)
