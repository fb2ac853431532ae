"""Analysis of runs: step metrics, tracking error for periodic references, FFT peak picking.

Pure functions on sampled arrays (time [s] and signals in SI), returning named records with a
``to_dict()`` that is JSON-ready (non-finite numbers become ``None``).

- :func:`step_metrics`: 10–90 % rise time, 2 % settling time, overshoot, steady-state error,
  peak torque and peak tip deflection of a step response (:class:`StepMetrics`).
- :func:`tracking_metrics`: RMS and max tracking error, gain and phase lag (first-harmonic fit
  at a known frequency, else cross-correlation) for periodic references
  (:class:`TrackingMetrics`).
- :func:`amplitude_spectrum` and :func:`find_peaks`: single-sided amplitude spectrum with a
  Hann window and refined peak frequencies (the paper's Fig. 8).
- :func:`margins` (re-exported from :mod:`controlcore.margins`): the sampled loop's spectral
  radius, delay and gain margins; :func:`closed_loop_mode` its first flexible mode.
- :func:`run_metrics`: the metrics of a whole run (a ``controlcore.experiment.RunResult``,
  simulated or recorded), the one function every entry point uses.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Literal, Protocol

import numpy as np
import numpy.typing as npt

from .margins import Margins, closed_loop_mode, margins

__all__ = [
    "Margins",
    "margins",
    "closed_loop_mode",
    "StepMetrics",
    "step_metrics",
    "TrackingMetrics",
    "tracking_metrics",
    "Spectrum",
    "SpectralPeak",
    "amplitude_spectrum",
    "find_peaks",
    "run_metrics",
    "json_ready",
    "STEP_KINDS",
    "TRACKING_KINDS",
]

FloatArray = npt.NDArray[np.float64]


def json_ready(v: Any) -> Any:
    """JSON-ready copy: numpy scalars made plain, non-finite floats → None, dict keys made
    strings, lists/tuples/arrays recursed, anything else by its ``str``."""
    if isinstance(v, bool | int | str) or v is None:
        return v
    if isinstance(v, np.bool_):
        return bool(v)
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, float | np.floating):
        return float(v) if math.isfinite(v) else None
    if isinstance(v, dict):
        return {str(k): json_ready(x) for k, x in v.items()}
    if isinstance(v, list | tuple | np.ndarray):
        return [json_ready(x) for x in v]
    return str(v)


def _json_ready(d: dict) -> dict:
    out = json_ready(d)
    assert isinstance(out, dict)
    return out


def _as_arrays(t: npt.ArrayLike, *signals: npt.ArrayLike) -> list[FloatArray]:
    ta = np.asarray(t, dtype=float)
    if ta.ndim != 1 or ta.size < 2:
        raise ValueError(f"t must be 1-D with at least 2 samples, got shape {ta.shape}")
    out = [ta]
    for s in signals:
        a = np.asarray(s, dtype=float)
        if a.shape[0] != ta.size:
            raise ValueError(f"signals must have len(t) = {ta.size} samples, got {a.shape}")
        out.append(a)
    return out


# --- steps --------------------------------------------------------------------------------
@dataclass(frozen=True)
class StepMetrics:
    """Metrics of a step response. Times from the step instant [s]; angles [rad]."""

    target: float  # [rad] final reference value
    initial: float  # [rad] value before the step
    final_value: float  # [rad] mean over the record's tail
    rise_time: float  # [s] 10 % → 90 % of the move (inf if never reached)
    settling_time: float  # [s] last exit from the ±band around target (inf if not settled)
    overshoot: float  # [%] of the move, 0 when none
    steady_state_error: float  # [rad] target − final_value
    peak_torque: float  # [N m] max |τ| (nan without torque)
    peak_tip_deflection: float  # [m] max |w(L)| (nan without deflection)
    band: float  # [-] settling band as a fraction of the move (0.02)

    @property
    def settled(self) -> bool:
        return math.isfinite(self.settling_time)

    def to_dict(self) -> dict:
        d = _json_ready(asdict(self))
        d["settled"] = self.settled
        return d


def step_metrics(
    t: npt.ArrayLike,
    y: npt.ArrayLike,
    target: float,
    *,
    initial: float | None = None,
    t_step: float = 0.0,
    band: float = 0.02,
    torque: npt.ArrayLike | None = None,
    tip_deflection: npt.ArrayLike | None = None,
    tail: float = 0.05,
) -> StepMetrics:
    """Step-response metrics of ``y`` [rad] sampled at ``t`` [s] for a step at ``t_step``.

    ``initial`` defaults to the last sample before ``t_step`` (or the first sample). Settling is
    the last time ``|y − target| > band·|target − initial|`` (measured from ``t_step``); if the
    record ends outside the band the settling time is ``inf``. ``tail`` is the fraction of the
    record (at least one sample) averaged for the final value. ``torque`` [N m] and
    ``tip_deflection`` [m] are optional, for their peaks.
    """
    ta, ya = _as_arrays(t, y)
    if not 0 < band < 1:
        raise ValueError(f"band must be in (0, 1), got {band}")
    after = ta >= t_step - 1e-12
    if not np.any(after):
        raise ValueError("t_step lies after the record")
    i0 = int(np.argmax(after))
    y0 = float(ya[max(i0 - 1, 0)] if i0 > 0 else ya[0]) if initial is None else float(initial)
    move = float(target) - y0
    if move == 0.0:
        raise ValueError("target equals the initial value: no step to measure")
    sgn = 1.0 if move > 0 else -1.0
    tt, yy = ta[i0:] - ta[i0] + (ta[i0] - t_step), ya[i0:]
    # Progress along the move, 0 at the start and 1 at the target.
    prog = (yy - y0) / move

    def first_crossing(level: float) -> float:
        idx = np.nonzero(prog >= level)[0]
        if idx.size == 0:
            return math.inf
        k = int(idx[0])
        if k == 0:
            return float(tt[0])
        # Linear interpolation between the samples around the crossing.
        p0, p1 = prog[k - 1], prog[k]
        frac = (level - p0) / (p1 - p0) if p1 != p0 else 0.0
        return float(tt[k - 1] + frac * (tt[k] - tt[k - 1]))

    rise = first_crossing(0.9) - first_crossing(0.1)
    outside = np.nonzero(np.abs(yy - target) > band * abs(move))[0]
    if outside.size == 0:
        settling = float(tt[0])
    elif outside[-1] == yy.size - 1:
        settling = math.inf
    else:
        settling = float(tt[outside[-1] + 1])
    n_tail = max(1, int(round(tail * yy.size)))
    final = float(np.mean(yy[-n_tail:]))
    peak_excess = float(np.max(sgn * (yy - target)))
    overshoot = max(0.0, 100.0 * peak_excess / abs(move))
    peak_tau = math.nan if torque is None else float(np.max(np.abs(_as_arrays(t, torque)[1])))
    peak_tip = (
        math.nan
        if tip_deflection is None
        else float(np.max(np.abs(_as_arrays(t, tip_deflection)[1])))
    )
    return StepMetrics(
        target=float(target),
        initial=y0,
        final_value=final,
        rise_time=rise,
        settling_time=settling,
        overshoot=overshoot,
        steady_state_error=float(target) - final,
        peak_torque=peak_tau,
        peak_tip_deflection=peak_tip,
        band=band,
    )


# --- tracking -----------------------------------------------------------------------------
@dataclass(frozen=True)
class TrackingMetrics:
    """Tracking of a periodic reference over the analysed window."""

    rms_error: float  # [rad]
    max_error: float  # [rad]
    gain: float  # [-] output/reference amplitude at the fundamental
    phase_lag: float  # [rad] positive when the output lags
    time_lag: float  # [s] phase_lag / ω
    frequency_hz: float  # [Hz] fundamental used
    method: str  # "harmonic_fit" or "cross_correlation"

    def to_dict(self) -> dict:
        return _json_ready(asdict(self))


def _harmonic_fit(t: FloatArray, x: FloatArray, w: float) -> tuple[float, float]:
    """Amplitude and phase of x ≈ a·sin(wt + φ) + c (least squares)."""
    basis = np.column_stack([np.sin(w * t), np.cos(w * t), np.ones_like(t)])
    (s, c, _), *_ = np.linalg.lstsq(basis, x, rcond=None)
    return float(math.hypot(s, c)), float(math.atan2(c, s))


def tracking_metrics(
    t: npt.ArrayLike,
    reference: npt.ArrayLike,
    y: npt.ArrayLike,
    *,
    frequency_hz: float | None = None,
    t_from: float = 0.0,
    t_to: float | None = None,
    method: Literal["harmonic_fit", "cross_correlation"] = "harmonic_fit",
) -> TrackingMetrics:
    """Tracking error of ``y`` against ``reference`` (both [rad]) over [t_from, t_to) [s].

    The fundamental is ``frequency_hz`` or, when not given, the largest peak of the
    reference's spectrum. ``method="harmonic_fit"`` fits both signals with a sine at that
    frequency: the phase lag is the difference of the fitted phases (wrapped to (−π, π]) and
    the gain the ratio of amplitudes. ``"cross_correlation"`` takes the lag of the peak of the
    (unbiased) cross-correlation within ± half a period, refined parabolically; it also works
    for non-sinusoidal periodic references but is biased by a window that is not a whole
    number of periods.
    """
    ta, ra, ya = _as_arrays(t, reference, y)
    keep = ta >= t_from
    if t_to is not None:
        keep &= ta < t_to
    if np.count_nonzero(keep) < 4:
        raise ValueError("fewer than 4 samples in the analysed window")
    if method not in ("harmonic_fit", "cross_correlation"):
        raise ValueError(f"method must be 'harmonic_fit' or 'cross_correlation', got {method!r}")
    ta, ra, ya = ta[keep], ra[keep], ya[keep]
    err = ra - ya
    rms = float(np.sqrt(np.mean(err**2)))
    mx = float(np.max(np.abs(err)))
    dt = float(np.median(np.diff(ta)))
    if frequency_hz is None:
        peaks = find_peaks(amplitude_spectrum(ra, dt, pad=4), n=1, min_hz=1.5 / (ta[-1] - ta[0]))
        if not peaks:
            raise ValueError("the reference has no spectral peak: give frequency_hz")
        f0 = peaks[0].frequency_hz
    else:
        if not (math.isfinite(frequency_hz) and frequency_hz > 0):
            raise ValueError(f"frequency_hz must be > 0, got {frequency_hz}")
        f0 = float(frequency_hz)
    w = 2.0 * math.pi * f0
    if method == "harmonic_fit":
        ar, pr = _harmonic_fit(ta, ra, w)
        ay, py = _harmonic_fit(ta, ya, w)
        lag = (pr - py + math.pi) % (2.0 * math.pi) - math.pi
        gain = ay / ar if ar > 0 else math.nan
        return TrackingMetrics(rms, mx, gain, lag, lag / w, f0, "harmonic_fit")
    from scipy.signal import correlate

    r0, y0 = ra - ra.mean(), ya - ya.mean()
    lags = np.arange(-r0.size + 1, r0.size)
    # Unbiased: divide by the overlap, else the finite record pulls the peak towards 0 lag.
    corr = correlate(y0, r0, mode="full", method="fft") / (r0.size - np.abs(lags))
    # A periodic signal correlates equally well every period: search within ± half a period.
    max_lag = min(r0.size // 4, int(0.5 / (f0 * dt)))
    window = np.abs(lags) <= max_lag
    k = int(np.argmax(np.where(window, corr, -np.inf)))
    shift = float(lags[k])
    if 0 < k < corr.size - 1:
        c0, c1, c2 = corr[k - 1], corr[k], corr[k + 1]
        den = c0 - 2.0 * c1 + c2
        if den != 0:
            shift += 0.5 * (c0 - c2) / den
    time_lag = shift * dt
    gain = float(np.std(y0) / np.std(r0)) if np.std(r0) > 0 else math.nan
    return TrackingMetrics(rms, mx, gain, w * time_lag, time_lag, f0, "cross_correlation")


# --- spectra ------------------------------------------------------------------------------
@dataclass(frozen=True)
class SpectralPeak:
    frequency_hz: float  # [Hz], refined between bins
    amplitude: float  # [signal unit] amplitude of the sine at that frequency

    def to_dict(self) -> dict:
        return _json_ready(asdict(self))


@dataclass(frozen=True)
class Spectrum:
    """Single-sided amplitude spectrum: a sine of amplitude A shows a peak of height ≈ A."""

    frequencies_hz: FloatArray  # [Hz]
    amplitude: FloatArray  # [signal unit]
    dt: float  # [s] sample period of the analysed signal

    def to_dict(self) -> dict:
        return {
            "frequencies_hz": self.frequencies_hz.tolist(),
            "amplitude": self.amplitude.tolist(),
            "dt": self.dt,
        }


def amplitude_spectrum(
    x: npt.ArrayLike, dt: float, *, window: str = "hann", detrend: bool = True, pad: int = 1
) -> Spectrum:
    """Amplitude spectrum of ``x`` sampled every ``dt`` [s].

    ``window`` is ``"hann"`` (default) or ``"rect"``; the amplitudes are divided by the window's
    coherent gain. ``detrend`` removes the mean. ``pad`` (≥ 1) zero-pads the record to ``pad``
    times its length, interpolating the spectrum (it adds no resolution).
    """
    a = np.asarray(x, dtype=float)
    if a.ndim != 1 or a.size < 4:
        raise ValueError(f"x must be 1-D with at least 4 samples, got shape {a.shape}")
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be finite and > 0, got {dt}")
    if not np.all(np.isfinite(a)):
        raise ValueError("x must be finite")
    if not (isinstance(pad, int) and 1 <= pad <= 64):
        raise ValueError(f"pad must be an integer in [1, 64], got {pad}")
    if detrend:
        a = a - a.mean()
    if window == "hann":
        w = np.hanning(a.size)
    elif window == "rect":
        w = np.ones(a.size)
    else:
        raise ValueError(f"window must be 'hann' or 'rect', got {window!r}")
    n_fft = a.size * pad
    spec = np.abs(np.fft.rfft(a * w, n=n_fft)) * 2.0 / np.sum(w)
    spec[0] *= 0.5
    freqs = np.fft.rfftfreq(n_fft, dt)
    return Spectrum(freqs, spec, float(dt))


def find_peaks(
    spectrum: Spectrum,
    n: int = 3,
    *,
    min_hz: float = 0.0,
    max_hz: float | None = None,
    min_separation_hz: float = 0.0,
    min_relative_height: float = 1e-3,
) -> list[SpectralPeak]:
    """The ``n`` largest local maxima of the spectrum in [min_hz, max_hz], sorted by frequency.

    Peaks lower than ``min_relative_height`` × the largest one are ignored; peaks closer than
    ``min_separation_hz`` to a larger one are dropped. Each frequency is refined by a parabola
    through the log-amplitudes of the three bins around the maximum.
    """
    f, amp = spectrum.frequencies_hz, spectrum.amplitude
    hi = f[-1] if max_hz is None else max_hz
    idx = np.arange(1, f.size - 1)
    is_max = (amp[idx] > amp[idx - 1]) & (amp[idx] >= amp[idx + 1])
    cand = idx[is_max & (f[idx] >= min_hz) & (f[idx] <= hi)]
    if cand.size == 0:
        return []
    top = float(np.max(amp[cand]))
    cand = cand[amp[cand] >= min_relative_height * top]
    order = cand[np.argsort(amp[cand])[::-1]]
    chosen: list[int] = []
    for k in order:
        if all(abs(f[k] - f[j]) >= min_separation_hz for j in chosen):
            chosen.append(int(k))
        if len(chosen) == n:
            break
    df = f[1] - f[0]
    peaks = []
    for k in chosen:
        a0, a1, a2 = (math.log(max(amp[j], 1e-300)) for j in (k - 1, k, k + 1))
        den = a0 - 2.0 * a1 + a2
        delta = 0.5 * (a0 - a2) / den if den != 0 else 0.0
        delta = max(-0.5, min(0.5, delta))
        peak_amp = math.exp(a1 - 0.25 * (a0 - a2) * delta)
        peaks.append(SpectralPeak(float(f[k] + delta * df), float(peak_amp)))
    return sorted(peaks, key=lambda p: p.frequency_hz)


# --- whole runs ---------------------------------------------------------------------------
#: Reference kinds measured as a rest-to-rest move (step metrics from ``start``).
STEP_KINDS = ("step", "ramp", "trapezoid", "minimum_jerk")
#: Reference kinds measured by tracking (error, gain, lag over the active window).
TRACKING_KINDS = ("sine", "square", "chirp")
#: Angle signals measured against the reference when the run has them: the encoder's hub
#: angle and the gauge-estimated tip angle (every run), and the simulator's truth.
_ANGLES = ("hub_angle", "tip_angle", "true_hub_angle", "true_tip_angle")


class _Run(Protocol):
    t: FloatArray
    meta: dict[str, Any]

    def __getitem__(self, name: str) -> FloatArray: ...

    def __contains__(self, name: object) -> bool: ...


def run_metrics(result: _Run, *, settle_periods: float = 1.0) -> dict[str, Any]:
    """Metrics of one run, JSON-ready; ``result.meta["reference"]`` is its reference spec.

    Always: ``n_samples``, ``duration_s``, ``peak_torque_nm``, ``peak_tip_deflection_m`` (the
    gauge estimate; ``peak_true_tip_deflection_m`` too when the truth is there),
    ``rms_tracking_error_rad`` (reference − encoder angle), ``rms_tracking_error_tip_rad``
    (reference − estimated tip angle), ``final_hub_angle_rad``,
    ``final_tip_angle_rad``, and ``timing`` when the run carries loop timing and did not run
    in virtual time (``meta["clock"] == "virtual"``: the same spec gives the same metrics,
    whichever entry point ran it and how busy the machine was). Only samples
    while RUNNING count when a ``mode`` column is there (a recording's last row is the cycle
    after the stop).

    Step-like references (:data:`STEP_KINDS`) add ``step_<angle>`` for each angle signal
    present (see :func:`step_metrics`): target offset + amplitude, initial value the offset,
    measured from the reference's ``start``. Periodic ones (:data:`TRACKING_KINDS`) add
    ``tracking_<angle>`` over the reference's active window, skipping the first
    ``settle_periods`` periods (the transient) when enough record remains: a harmonic fit at
    the frequency for sine and square, a cross-correlation lag at the mean frequency for a
    chirp. A metric that cannot be computed leaves ``metrics_error`` instead of raising.
    """
    t_all = np.asarray(result.t, dtype=float)
    n = int(t_all.size)
    out: dict[str, Any] = {"n_samples": n}
    if n < 2:
        return _json_ready(out)
    keep = np.ones(n, dtype=bool)
    if "mode" in result:
        running = np.asarray(result["mode"]) == 1
        if np.count_nonzero(running) >= 2:
            keep = running
    col = {name: np.asarray(result[name], dtype=float)[keep] for name in _present(result)}
    t = t_all[keep]
    dt = float(np.median(np.diff(t)))
    out["n_samples"] = int(t.size)
    # rounded to 1 ns: loop time is a running sum of periods (20 s reads 20.0000000000015)
    out["duration_s"] = round(float(t[-1] - t[0] + dt), 9)
    out["peak_torque_nm"] = float(np.max(np.abs(col["torque"])))
    out["peak_tip_deflection_m"] = float(np.max(np.abs(col["tip_deflection"])))
    if "true_tip_deflection" in col:
        out["peak_true_tip_deflection_m"] = float(np.max(np.abs(col["true_tip_deflection"])))
    err = col["reference"] - col["hub_angle"]
    out["rms_tracking_error_rad"] = float(np.sqrt(np.mean(err**2)))
    err_tip = col["reference"] - col["tip_angle"]
    out["rms_tracking_error_tip_rad"] = float(np.sqrt(np.mean(err_tip**2)))
    out["final_hub_angle_rad"] = float(col["hub_angle"][-1])
    out["final_tip_angle_rad"] = float(col["tip_angle"][-1])
    # Loop timing says something about a real-time run only; a virtual-time experiment's
    # exec times vary from run to run and would make its metrics irreproducible.
    if "period_error" in col and "exec_time" in col and result.meta.get("clock") != "virtual":
        pe = np.abs(col["period_error"])
        out["timing"] = {
            "period_error_p50_s": float(np.percentile(pe, 50)),
            "period_error_p99_s": float(np.percentile(pe, 99)),
            "period_error_max_s": float(pe.max()),
            "exec_time_p50_s": float(np.percentile(col["exec_time"], 50)),
            "exec_time_p99_s": float(np.percentile(col["exec_time"], 99)),
        }
    reference = dict(result.meta.get("reference") or {})
    kind = reference.get("kind")
    angles = [a for a in _ANGLES if a in col]
    # Run time: t is measured from the run's start, as the reference's own clock.
    tr = t - t_all[0]
    try:
        if kind in STEP_KINDS:
            offset = float(reference.get("offset", 0.0))
            target = offset + float(reference["amplitude"])
            if target != offset:
                for name in angles:
                    m = step_metrics(
                        tr, col[name], target, initial=offset,
                        t_step=float(reference.get("start", 0.0)),
                        torque=col["torque"], tip_deflection=col["tip_deflection"],
                    )  # fmt: skip
                    out[f"step_{name}"] = m.to_dict()
        elif kind in TRACKING_KINDS:
            out.update(_tracking(tr, col, reference, angles, settle_periods))
    except (ValueError, KeyError, TypeError, FloatingPointError) as exc:
        out["metrics_error"] = f"{type(exc).__name__}: {exc}"
    return _json_ready(out)


def _present(result: _Run) -> list[str]:
    names = ["torque", "tip_deflection", "reference", "hub_angle", "tip_angle"]
    optional = ("true_tip_deflection", "period_error", "exec_time", *_ANGLES)
    return names + [n for n in optional if n in result and n not in names]


def _tracking(
    t: FloatArray,
    col: dict[str, FloatArray],
    reference: dict[str, Any],
    angles: list[str],
    settle_periods: float,
) -> dict[str, Any]:
    start = float(reference.get("start", 0.0))
    duration = reference.get("duration")
    end = start + float(duration) if duration is not None else math.inf
    if reference["kind"] == "chirp":
        f0 = 0.5 * (float(reference.get("f0_hz", 0.1)) + float(reference.get("f1_hz", 10.0)))
        method: Literal["harmonic_fit", "cross_correlation"] = "cross_correlation"
        skip = 0.0
    else:
        f0 = float(reference["frequency_hz"])
        method = "harmonic_fit"
        skip = settle_periods / f0
    dt = float(t[1] - t[0])
    t_end = min(end, float(t[-1]) + dt)  # the last sample covers one more period
    t_from = start + skip
    if t_end - t_from < 1.0 / f0 - 0.5 * dt:  # under a period after the transient: keep it
        t_from = start
    out: dict[str, Any] = {}
    for name in angles:
        m = tracking_metrics(
            t, col["reference"], col[name], frequency_hz=f0,
            t_from=t_from, t_to=None if math.isinf(end) else end, method=method,
        )  # fmt: skip
        out[f"tracking_{name}"] = {**m.to_dict(), "analysed_from_s": t_from}
    return out
