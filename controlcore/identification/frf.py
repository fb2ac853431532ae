"""Frequency-response estimate with coherence and per-line variance (periodic excitation).

With the reference ``r`` of the weak PD as the instrument, the torque u and every output y are
responses to r, so for each output

    Ĝ(f) = S_ry(f) / S_ru(f)

(scipy.signal.csd over whole periods, rectangular window, no overlap: each period is one
segment, leakage-free in steady state). Open loop (r = u) this is the textbook H1 = S_uy/S_uu;
under the PD it stays unbiased because the sensor noise the PD feeds back into u is
uncorrelated with r. Coherence γ²_ry = |S_ry|²/(S_rr S_yy) (scipy.signal.welch and csd on the
same segments, at the excited lines) says how much of y the excitation explains.

Variance: per period p and excited line k the residual ê_p = Y_p − Ĝ U_p is the measurement
noise seen through the estimator; σ²(k) = Σ_p |ê_p|²/(P − 1) / (P |Ū|²) is the variance of
Ĝ(k). Sensor noise is smooth in frequency, so σ² is averaged over ±``smooth`` neighbouring
lines (more degrees of freedom). Quantisation of a periodic signal repeats every period and is
invisible in that spread, so a floor N·Δ²/12/|Ū|² (the quantiser's white-noise variance in one
period's DFT, not reduced by averaging) is added for each channel's resolution Δ.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from scipy import signal

__all__ = ["FrequencyResponse", "estimate_frf"]

FloatArray = npt.NDArray[np.float64]
ComplexArray = npt.NDArray[np.complex128]


@dataclass
class FrequencyResponse:
    """Ĝ from torque to each output at the excited lines, with coherence and variance."""

    frequencies_hz: FloatArray  # excited lines
    outputs: tuple[str, ...]
    units: dict[str, str]  # output → unit of Ĝ ("rad/(N m)", "1/(N m)")
    G: ComplexArray  # (n_outputs, n_lines)
    variance: FloatArray  # (n_outputs, n_lines): E|Ĝ − G|²
    coherence: FloatArray  # (n_outputs, n_lines): γ² between r and y
    coherence_u: FloatArray  # (n_lines,): γ² between r and u
    periods: int  # periods averaged
    rate_hz: float
    meta: dict = field(default_factory=dict)

    @property
    def omega(self) -> FloatArray:
        return 2.0 * np.pi * self.frequencies_hz

    def to_dict(self) -> dict:
        return {
            "frequencies_hz": self.frequencies_hz.tolist(),
            "outputs": list(self.outputs),
            "units": dict(self.units),
            "magnitude": np.abs(self.G).tolist(),
            "phase_deg": np.degrees(np.angle(self.G)).tolist(),
            "std": np.sqrt(self.variance).tolist(),
            "coherence": self.coherence.tolist(),
            "coherence_torque": self.coherence_u.tolist(),
            "periods": self.periods,
            "rate_hz": self.rate_hz,
            **self.meta,
        }


def _smooth(x: FloatArray, half: int) -> FloatArray:
    if half <= 0:
        return x
    kernel = np.ones(2 * half + 1)
    num = np.convolve(x, kernel, mode="same")
    den = np.convolve(np.ones_like(x), kernel, mode="same")
    return num / den


def estimate_frf(
    reference: npt.ArrayLike,
    torque: npt.ArrayLike,
    outputs: dict[str, npt.ArrayLike],
    *,
    rate_hz: float,
    samples_per_period: int,
    lines: npt.ArrayLike,
    discard_periods: int = 1,
    resolution: dict[str, float] | None = None,
    units: dict[str, str] | None = None,
    smooth: int = 7,
) -> FrequencyResponse:
    """Ĝ = S_ry/S_ru for each output, on the DFT ``lines`` of one period.

    ``reference``, ``torque`` [N m] and each output are sampled at ``rate_hz``; the first
    ``discard_periods`` periods (the fade-in and its transient) are dropped, then every whole
    period is one segment. ``resolution``: output → quantisation step (the variance floor).
    """
    n = int(samples_per_period)
    r = np.asarray(reference, dtype=float)
    u = np.asarray(torque, dtype=float)
    P = r.size // n - discard_periods
    if P < 2:
        raise ValueError("need at least two periods after the discarded ones")
    sl = slice(discard_periods * n, (discard_periods + P) * n)
    r, u = r[sl], u[sl]
    k = np.asarray(lines, dtype=np.int64)
    kw = {"fs": rate_hz, "window": "boxcar", "nperseg": n, "noverlap": 0, "detrend": False}
    f, S_ru = signal.csd(r, u, **kw)
    _, S_rr = signal.welch(r, **kw)
    _, S_uu = signal.welch(u, **kw)
    S_rr = S_rr[k]
    U = np.fft.rfft(u.reshape(P, n), axis=1)[:, k]
    U_mean = U.mean(axis=0)
    names = tuple(outputs)
    G = np.empty((len(names), k.size), dtype=complex)
    var = np.empty((len(names), k.size))
    coh = np.empty((len(names), k.size))
    res = resolution or {}
    for j, name in enumerate(names):
        y = np.asarray(outputs[name], dtype=float)[sl]
        _, S_ry = signal.csd(r, y, **kw)
        _, S_yy = signal.welch(y, **kw)
        # csd conjugates its first argument: S_ry = E[R* Y], so S_ry/S_ru = Y/U per line.
        G[j] = S_ry[k] / S_ru[k]
        coh[j] = np.abs(S_ry[k]) ** 2 / (S_rr * S_yy[k])
        Y = np.fft.rfft(y.reshape(P, n), axis=1)[:, k]
        e = Y - G[j] * U
        noise = _smooth(np.sum(np.abs(e) ** 2, axis=0) / (P - 1), smooth)
        floor = n * res.get(name, 0.0) ** 2 / 12.0
        var[j] = (noise / P + floor) / np.abs(U_mean) ** 2
    return FrequencyResponse(
        frequencies_hz=f[k],
        outputs=names,
        units=dict(units or {}),
        G=G,
        variance=var,
        coherence=coh,
        coherence_u=np.abs(S_ru[k]) ** 2 / (S_rr * S_uu[k]),
        periods=P,
        rate_hz=float(rate_hz),
    )
