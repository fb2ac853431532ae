"""Step metrics, tracking metrics and spectra against signals whose answers are known."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from controlcore.analysis import amplitude_spectrum, find_peaks, step_metrics, tracking_metrics

DT = 1e-3


def test_first_order_step_has_the_textbook_rise_and_settling_times() -> None:
    tau = 0.2
    t = np.arange(0, 3.0, DT)
    y = 1.57 * (1 - np.exp(-t / tau))
    torque = 2.0 * np.exp(-t / tau)
    tip = -0.05 * np.exp(-t / tau)
    m = step_metrics(t, y, 1.57, initial=0.0, torque=torque, tip_deflection=tip)
    # 10–90 %: τ·ln 9; 2 % band: τ·ln 50. Linear interpolation between 1 ms samples puts the
    # rise within 1e-5 s; settling is reported at a sample, so within one period.
    assert m.rise_time == pytest.approx(tau * math.log(9), abs=1e-5)
    assert m.settling_time == pytest.approx(tau * math.log(50), abs=DT)
    assert m.overshoot == 0.0
    assert m.peak_torque == pytest.approx(2.0)
    assert m.peak_tip_deflection == pytest.approx(0.05)
    assert abs(m.steady_state_error) < 1e-5  # e^{-t/τ} over the tail is below 1e-5·1.57


def test_second_order_overshoot_matches_the_formula() -> None:
    zeta, wn = 0.3, 8.0
    wd = wn * math.sqrt(1 - zeta**2)
    t = np.arange(0, 6.0, DT)
    y = 1 - np.exp(-zeta * wn * t) * (
        np.cos(wd * t) + zeta / math.sqrt(1 - zeta**2) * np.sin(wd * t)
    )
    m = step_metrics(t, -0.5 + y, 0.5, initial=-0.5)
    expected = 100 * math.exp(-zeta * math.pi / math.sqrt(1 - zeta**2))
    # The sampled peak is within (wd·dt)²/2 ≈ 3e-5 (relative) of the true one.
    assert m.overshoot == pytest.approx(expected, rel=1e-3)
    # Settling: envelope e^{-ζωn t}·(1/√(1−ζ²)) = 0.02 gives a bound the true value is below.
    bound = -math.log(0.02 * math.sqrt(1 - zeta**2)) / (zeta * wn)
    assert 0.5 * bound < m.settling_time <= bound


def test_an_unsettled_response_reports_inf_and_serialises_as_null() -> None:
    t = np.arange(0, 1.0, DT)
    y = 1.0 + 0.1 * np.sin(20 * t)  # rings ±10 % around the target for ever
    m = step_metrics(t, y, 1.0, initial=0.0)
    assert math.isinf(m.settling_time) and not m.settled
    d = m.to_dict()
    assert d["settling_time"] is None and d["settled"] is False
    json.dumps(d, allow_nan=False)  # raises if any NaN/inf leaked


def test_step_metrics_refuse_a_step_of_zero() -> None:
    with pytest.raises(ValueError, match="no step"):
        step_metrics([0.0, 1.0], [1.0, 1.0], 1.0)


def test_tracking_metrics_recover_gain_and_phase_lag() -> None:
    f = 0.318
    w = 2 * math.pi * f
    t = np.arange(0, 5.0 + 8 / f, DT)  # the window after t_from = 5 s holds 8 whole periods
    ref = 0.2617 * np.sin(w * t)
    lag = 0.15  # [rad]
    y = 0.9 * 0.2617 * np.sin(w * t - lag)
    fit = tracking_metrics(t, ref, y, frequency_hz=f, t_from=5.0)
    # A least-squares fit of exact sines: errors are round-off only.
    assert fit.phase_lag == pytest.approx(lag, abs=1e-6)
    assert fit.gain == pytest.approx(0.9, rel=1e-6)
    assert fit.time_lag == pytest.approx(lag / w, rel=1e-6)
    # Without the frequency: the fundamental from the spectrum (0.04 Hz bins, refined to
    # ~1e-3 Hz), then the same fit; a 1e-3 Hz error over 8 periods shifts the phase ~0.03 rad.
    est = tracking_metrics(t, ref, y, t_from=5.0)
    assert est.frequency_hz == pytest.approx(f, abs=3e-3)
    assert est.phase_lag == pytest.approx(lag, abs=0.01)
    xc = tracking_metrics(t, ref, y, frequency_hz=f, t_from=5.0, method="cross_correlation")
    # Cross-correlation: the overlap at lag k is not a whole number of periods, which biases
    # the peak by ~1/(ω·T·ω) ≈ 5 ms here (T = 25 s); 10 ms still tells a 75 ms lag apart.
    assert xc.time_lag == pytest.approx(lag / w, abs=0.01)
    e = ref - y
    assert fit.rms_error == pytest.approx(np.sqrt(np.mean(e[t >= 5.0] ** 2)))
    assert fit.max_error == pytest.approx(np.max(np.abs(e[t >= 5.0])))


def test_spectrum_peaks_give_frequency_and_amplitude_of_sines() -> None:
    t = np.arange(0, 10.0, DT)
    x = 0.08 * np.sin(2 * math.pi * 1.98 * t) + 0.01 * np.sin(2 * math.pi * 8.6 * t + 1.0)
    x += 0.002 * np.sin(2 * math.pi * 19.07 * t)
    spec = amplitude_spectrum(x, DT)
    peaks = find_peaks(spec, 3, min_hz=0.5, min_separation_hz=1.0)
    # The bins are 0.1 Hz apart; the log-parabola through three Hann-windowed bins locates a
    # sine within ~1 % of a bin and its amplitude within ~2 %.
    assert [p.frequency_hz for p in peaks] == pytest.approx([1.98, 8.6, 19.07], abs=0.005)
    assert [p.amplitude for p in peaks] == pytest.approx([0.08, 0.01, 0.002], rel=0.02)


def test_spectrum_validates_its_input() -> None:
    with pytest.raises(ValueError, match="finite"):
        amplitude_spectrum([0.0, 1.0, math.nan, 0.0, 1.0], DT)
    with pytest.raises(ValueError, match="dt"):
        amplitude_spectrum(np.zeros(10), 0.0)
    with pytest.raises(ValueError, match="window"):
        amplitude_spectrum(np.zeros(10), DT, window="kaiser")
