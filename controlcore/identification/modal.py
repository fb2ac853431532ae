"""Modal fit of a sampled frequency response: ωᵢ, ζᵢ and residues with 95 % intervals.

The rig is sampled (zero-order hold, transport delay D = n_d·T + f), so the model is written
in z = e^{jωT} where it is exact rather than in s where the hold and the delay would only be
approximated. For output j:

    G_j(z) = z^{−n_d} [ Σᵢ (a_ij z⁻¹ + b_ij z⁻²) / Dᵢ(z) + c0_j + c1_j z⁻¹ ]
             (+ z^{−n_d} (h1 z⁻¹ + h2 z⁻²)/(1 − z⁻¹)² for the hub angle: the rigid body)

with Dᵢ(z) = (1 − pᵢz⁻¹)(1 − p̄ᵢz⁻¹), pᵢ = e^{λᵢT}, λᵢ = −ζᵢωᵢ + jωᵢ√(1 − ζᵢ²): the poles are
the continuous rig's, exactly. A ZOH mode with a fractional delay has a numerator of degree 3
in z⁻¹; its z⁻³ part is a constant times z⁻¹, which c1_j carries. One extra undamped term at
ω_r above the band stands for the modes out of band (its residue is per output, ω_r shared).

The poles are shared by all outputs; given them, the numerators are a weighted linear least
squares problem, so the poles are found by variable projection (scipy.optimize.least_squares
on the projected residual, weights 1/σ from the FRF's variance). Intervals: the full
Jacobian J of the weighted residual at the optimum, covariance s²(JᵀJ)⁻¹ with
s² = max(1, χ²/dof) (model error widens them, never narrows), ±1.96σ.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from scipy.optimize import least_squares
from scipy.signal import find_peaks

from .frf import FrequencyResponse

__all__ = ["ModalFit", "Mode", "fit_modes", "Z95"]

FloatArray = npt.NDArray[np.float64]
ComplexArray = npt.NDArray[np.complex128]

#: Two-sided 95 % quantile of the normal distribution.
Z95 = 1.959963984540054


@dataclass(frozen=True)
class Mode:
    """One identified mode, with standard deviations and 95 % half-widths."""

    omega_rad_s: float
    omega_std: float
    zeta: float
    zeta_std: float
    residues: dict[str, complex]  # output → plant residue (continuous, delay and hold removed)
    residue_abs_std: dict[str, float]

    @property
    def frequency_hz(self) -> float:
        return self.omega_rad_s / (2.0 * math.pi)

    @property
    def omega_ci95(self) -> tuple[float, float]:
        return (self.omega_rad_s - Z95 * self.omega_std, self.omega_rad_s + Z95 * self.omega_std)

    @property
    def zeta_ci95(self) -> tuple[float, float]:
        return (self.zeta - Z95 * self.zeta_std, self.zeta + Z95 * self.zeta_std)

    def to_dict(self) -> dict:
        return {
            "omega_rad_s": self.omega_rad_s,
            "omega_ci95": list(self.omega_ci95),
            "omega_pm95": Z95 * self.omega_std,
            "frequency_hz": self.frequency_hz,
            "frequency_pm95_hz": Z95 * self.omega_std / (2 * math.pi),
            "zeta": self.zeta,
            "zeta_ci95": list(self.zeta_ci95),
            "zeta_pm95": Z95 * self.zeta_std,
            "residues": {
                k: {
                    "abs": abs(v),
                    "phase_deg": math.degrees(math.atan2(v.imag, v.real)),
                    "abs_pm95": Z95 * self.residue_abs_std[k],
                }
                for k, v in self.residues.items()
            },
        }


@dataclass
class ModalFit:
    """The fitted modes and model; ``response(f)`` evaluates the fitted FRF."""

    modes: tuple[Mode, ...]
    outputs: tuple[str, ...]
    rate_hz: float
    delay_periods: int
    params: FloatArray  # nonlinear: ω₁..ωₘ, ζ₁..ζₘ, ω_r
    coefficients: FloatArray  # (n_outputs, n_basis)
    chi2_reduced: float
    dof: int
    covariance: FloatArray = field(repr=False)
    hub_output: str | None = None

    def response(self, frequencies_hz: npt.ArrayLike) -> ComplexArray:
        """Fitted Ĝ (n_outputs, n_freq) at ``frequencies_hz``."""
        f = np.asarray(frequencies_hz, dtype=float)
        z1 = np.exp(-2j * np.pi * f / self.rate_hz)
        out = np.empty((len(self.outputs), f.size), dtype=complex)
        for j, name in enumerate(self.outputs):
            poles = _poles(self.params, len(self.modes), 1.0 / self.rate_hz)
            basis = _basis(poles, z1, self.delay_periods, name == self.hub_output)
            out[j] = basis @ self.coefficients[j, : basis.shape[1]]
        return out

    def to_dict(self) -> dict:
        return {
            "modes": [m.to_dict() for m in self.modes],
            "outputs": list(self.outputs),
            "out_of_band_omega_rad_s": float(self.params[-1]),
            "chi2_reduced": self.chi2_reduced,
            "dof": self.dof,
            "delay_periods": self.delay_periods,
        }


def _poles(params: FloatArray, m: int, T: float) -> ComplexArray:
    """z-plane poles pᵢ = e^{λᵢT} of the m modes and the undamped out-of-band term."""
    w, z = params[:m], params[m : 2 * m]
    lam = -z * w + 1j * w * np.sqrt(np.clip(1.0 - z * z, 0.0, None))
    return np.exp(np.append(lam, 1j * params[2 * m]) * T)


def _basis(poles: ComplexArray, z1: ComplexArray, n_d: int, hub: bool) -> ComplexArray:
    """Columns at z⁻¹ = ``z1``: (z⁻¹, z⁻²)/Dᵢ per pole pair, 1, z⁻¹, (hub) rigid-body terms."""
    cols = []
    for p in poles:
        den = (1.0 - p * z1) * (1.0 - np.conj(p) * z1)
        cols += [z1 / den, z1 * z1 / den]
    cols += [np.ones_like(z1), z1]
    if hub:
        den = (1.0 - z1) ** 2
        cols += [z1 / den, z1 * z1 / den]
    return (z1**n_d)[:, None] * np.stack(cols, axis=1)


def _lstsq(A: FloatArray, b: FloatArray) -> FloatArray:
    """Least squares by normal equations on unit-norm columns: a 12-column problem; SVD
    (``numpy.linalg.lstsq``) costs 100× more here and the scaled Gram matrix is well posed."""
    norms = np.linalg.norm(A, axis=0)
    norms[norms == 0] = 1.0
    An = A / norms
    return np.linalg.solve(An.T @ An, An.T @ b) / norms


def _initial_modes(frf: FrequencyResponse, m: int, hub: str | None) -> FloatArray:
    """ωᵢ of the m most prominent peaks of the outputs' summed normalised |Ĝ|² [rad/s]."""
    mag = np.zeros(frf.frequencies_hz.size)
    for j, name in enumerate(frf.outputs):
        if name == hub and len(frf.outputs) > 1:
            continue  # the rigid body's 1/ω² hides the peaks
        a = np.abs(frf.G[j]) ** 2
        mag += a / np.median(a)
    logm = np.log(mag)
    peaks, props = find_peaks(logm, prominence=0.5)
    if peaks.size < m:
        raise ValueError(f"found {peaks.size} resonance peak(s) in the band, need {m}")
    best = peaks[np.argsort(props["prominences"])[::-1][:m]]
    return np.sort(frf.omega[best])


def _weighted(frf: FrequencyResponse) -> tuple[FloatArray, FloatArray]:
    """Data and weights stacked as real vectors: w·Re, w·Im with w = √2/σ."""
    w = np.sqrt(2.0 / frf.variance)
    return frf.G, w


def fit_modes(
    frf: FrequencyResponse,
    n_modes: int = 3,
    *,
    delay_s: float = 0.0,
    hub_output: str | None = "hub_angle",
    initial_omega: npt.ArrayLike | None = None,
    initial_zeta: float = 0.01,
) -> ModalFit:
    """Fit ``n_modes`` shared poles and per-output residues to ``frf`` (see the module doc).

    ``delay_s``: the rig's transport delay [s] (its whole periods become z^{−n_d}; the rest is
    in the numerators). ``hub_output``: the output that sees the rigid body (None: none).
    """
    m = int(n_modes)
    T = 1.0 / frf.rate_hz
    n_d = int(math.floor(delay_s / T + 1e-9))
    hub = hub_output if hub_output in frf.outputs else None
    z1 = np.exp(-2j * np.pi * frf.frequencies_hz * T)
    G, wts = _weighted(frf)
    f_top = float(frf.frequencies_hz.max())
    w0 = (
        np.sort(np.asarray(initial_omega, dtype=float))
        if initial_omega is not None
        else _initial_modes(frf, m, hub)
    )
    x0 = np.concatenate([w0, np.full(m, initial_zeta), [2.0 * math.pi * 1.6 * f_top]])
    lo = np.concatenate([0.5 * w0, np.full(m, 1e-5), [2.0 * math.pi * 1.05 * f_top]])
    hi = np.concatenate([2.0 * w0, np.full(m, 0.5), [0.45 * 2.0 * math.pi * frf.rate_hz]])
    x0 = np.clip(x0, lo * 1.0001, hi * 0.9999)

    def bases(x: FloatArray) -> list[ComplexArray]:
        poles = _poles(x, m, T)
        return [_basis(poles, z1, n_d, name == hub) for name in frf.outputs]

    def solve(x: FloatArray) -> tuple[list[FloatArray], FloatArray]:
        coefs, res = [], []
        for j, B in enumerate(bases(x)):
            A = np.vstack([(B * wts[j][:, None]).real, (B * wts[j][:, None]).imag])
            b = np.concatenate([(G[j] * wts[j]).real, (G[j] * wts[j]).imag])
            c = _lstsq(A, b)
            coefs.append(c)
            res.append(A @ c - b)
        return coefs, np.concatenate(res)

    sol = least_squares(lambda x: solve(x)[1], x0, bounds=(lo, hi), x_scale=x0, xtol=1e-12,
                        ftol=1e-12, gtol=1e-12, max_nfev=400)  # fmt: skip
    x = sol.x
    coefs, res = solve(x)
    n_basis = max(c.size for c in coefs)
    C = np.zeros((len(frf.outputs), n_basis))
    for j, c in enumerate(coefs):
        C[j, : c.size] = c
    # Full Jacobian over (nonlinear, every output's coefficients) of the weighted residual.
    sizes = [c.size for c in coefs]
    n_lin = sum(sizes)
    n_res = res.size

    def full_residual(xx: FloatArray, cc: list[FloatArray]) -> FloatArray:
        out = []
        for j, B in enumerate(bases(xx)):
            r = (B @ cc[j] - G[j]) * wts[j]
            out += [r.real, r.imag]
        return np.concatenate(out)

    J = np.zeros((n_res, x.size + n_lin))
    for i in range(x.size):
        h = 1e-6 * max(abs(x[i]), 1e-3)
        xp, xm = x.copy(), x.copy()
        xp[i] += h
        xm[i] -= h
        J[:, i] = (full_residual(xp, coefs) - full_residual(xm, coefs)) / (2 * h)
    row = 0
    col = x.size
    for j, B in enumerate(bases(x)):
        nl = 2 * B.shape[0]
        Bw = B * wts[j][:, None]
        J[row : row + nl // 2, col : col + sizes[j]] = Bw.real
        J[row + nl // 2 : row + nl, col : col + sizes[j]] = Bw.imag
        row += nl
        col += sizes[j]
    dof = n_res - J.shape[1]
    chi2 = float(res @ res) / dof
    cov = max(1.0, chi2) * np.linalg.pinv(J.T @ J)
    std = np.sqrt(np.clip(np.diag(cov), 0.0, None))

    # Residues of the plant, delay and hold removed; |r| std by the delta method.
    offsets = np.cumsum([x.size, *sizes[:-1]])
    modes = []
    for i in range(m):
        residues: dict[str, complex] = {}
        r_std: dict[str, float] = {}
        for j, name in enumerate(frf.outputs):

            def res_of(v: FloatArray, i: int = i, j: int = j) -> complex:
                xx, ab = v[: x.size], v[x.size :]
                return _plant_residue(xx, m, i, ab[0], ab[1], T, delay_s, n_d)

            idx = [*range(x.size), offsets[j] + 2 * i, offsets[j] + 2 * i + 1]
            v0 = np.concatenate([x, coefs[j][2 * i : 2 * i + 2]])
            r0 = res_of(v0)
            grad = np.zeros(v0.size)
            for q in range(v0.size):
                h = 1e-6 * max(abs(v0[q]), 1e-12)
                vp, vm = v0.copy(), v0.copy()
                vp[q] += h
                vm[q] -= h
                grad[q] = (abs(res_of(vp)) - abs(res_of(vm))) / (2 * h)
            sub = cov[np.ix_(idx, idx)]
            residues[name] = r0
            r_std[name] = float(math.sqrt(max(grad @ sub @ grad, 0.0)))
        modes.append(
            Mode(
                omega_rad_s=float(x[i]),
                omega_std=float(std[i]),
                zeta=float(x[m + i]),
                zeta_std=float(std[m + i]),
                residues=residues,
                residue_abs_std=r_std,
            )
        )
    return ModalFit(
        modes=tuple(modes),
        outputs=frf.outputs,
        rate_hz=frf.rate_hz,
        delay_periods=n_d,
        params=x,
        coefficients=C,
        chi2_reduced=chi2,
        dof=dof,
        covariance=cov,
        hub_output=hub,
    )


def _plant_residue(
    x: FloatArray, m: int, i: int, a: float, b: float, T: float, delay_s: float, n_d: int
) -> complex:
    """Continuous residue of the plant at λᵢ from the sampled term z^{−n_d}(a z⁻¹ + b z⁻²)/Dᵢ.

    Near p = e^{λT}, z − p ≈ pT(s − λ); a continuous r/(s − λ) behind a hold and a delay D
    samples to a z-residue p·T·r·e^{−λD}(1 − e^{−λT})/(λT), which is inverted here.
    """
    p = _poles(x, m, T)[i]
    lam = np.log(p) / T
    res_z = p ** (1 - n_d) * (a / p + b / p**2) / (1.0 - np.conj(p) / p)
    hold = (1.0 - np.exp(-lam * T)) / (lam * T)
    return complex(res_z / (p * T) / (np.exp(-lam * delay_s) * hold))
