"""The pieces of identification without the rig: excitation design, FRF estimator, modal fit.

Expectations are independent of the code under test: a synthetic discrete-time system whose
poles and noise we choose (the fit's intervals must cover them at the nominal rate), and the
exact ZOH FRF of the rig's model from scipy.signal.cont2discrete (the estimator must find it).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydantic import ValidationError
from scipy import signal

from controlcore.identification import (
    ExcitationConfig,
    FrequencyResponse,
    design_excitation,
    estimate_frf,
    fit_modes,
)
from controlcore.model import FlexLinkModel

RATE_HZ = 1000.0
T = 1.0 / RATE_HZ


def _modal_frf(omegas, zetas, nums, f_hz, delay_periods=1):
    """Σ (a z⁻¹ + b z⁻²)/((1 − p z⁻¹)(1 − p̄ z⁻¹)) · z^{−n_d}, written out by hand."""
    z1 = np.exp(-2j * np.pi * f_hz * T)
    g = np.zeros_like(z1)
    for w, z, (a, b) in zip(omegas, zetas, nums, strict=True):
        p = np.exp((-z * w + 1j * w * math.sqrt(1 - z * z)) * T)
        g += (a * z1 + b * z1 * z1) / ((1 - p * z1) * (1 - np.conj(p) * z1))
    return g * z1**delay_periods


def test_modal_fit_intervals_cover_the_true_poles_at_their_nominal_rate() -> None:
    """40 noisy copies of a known 3-mode response: each 95 % interval should miss ~2 times.

    With n = 40 and p = 0.95 the number covered is ≥ 34 with probability 0.997 (binomial), so
    a correct interval passes and an interval half as wide as it should be (coverage ≈ 0.67,
    ~27 of 40) fails."""
    f = np.arange(10, 301) / 5.0  # 2 … 60 Hz by 0.2 Hz
    omegas, zetas = (58.85, 137.6, 297.05), (0.0142, 0.0089, 0.0018)
    nums = [(2e-3, -1.9e-3), (4e-3, -3.5e-3), (1e-3, -0.8e-3)]
    truth = _modal_frf(omegas, zetas, nums, f)
    sigma = 0.02 * np.median(np.abs(truth))  # 2 % of the typical |G|: a noisy estimate
    rng = np.random.default_rng(7)
    covered = np.zeros(3, dtype=int)
    zeta_covered = np.zeros(3, dtype=int)
    for _ in range(40):
        noise = sigma / math.sqrt(2) * (rng.normal(size=f.size) + 1j * rng.normal(size=f.size))
        frf = FrequencyResponse(
            frequencies_hz=f,
            outputs=("strain_0",),
            units={},
            G=(truth + noise)[None, :],
            variance=np.full((1, f.size), sigma**2),
            coherence=np.ones((1, f.size)),
            coherence_u=np.ones(f.size),
            periods=5,
            rate_hz=RATE_HZ,
        )
        fit = fit_modes(frf, 3, delay_s=T, hub_output=None)
        for i, mode in enumerate(fit.modes):
            lo, hi = mode.omega_ci95
            covered[i] += lo <= omegas[i] <= hi
            zlo, zhi = mode.zeta_ci95
            zeta_covered[i] += zlo <= zetas[i] <= zhi
    assert np.all(covered >= 34), covered
    assert np.all(zeta_covered >= 34), zeta_covered


def test_excitation_is_a_flat_multisine_with_the_peak_it_was_asked_for() -> None:
    cfg = ExcitationConfig(torque_amplitude_nm=0.3)
    exc = design_excitation(cfg, FlexLinkModel(None, 5))
    n = cfg.samples_per_period
    assert exc.scale == 1.0  # 0.3 N·m is far from the default guards on the nominal rig
    steady = exc.torque[n:]
    assert np.max(np.abs(steady)) == pytest.approx(0.3, rel=1e-9)
    # Periodic after the fade-in, and only the lines 2.0 … 60.0 Hz carry power.
    np.testing.assert_allclose(steady[:n], steady[n : 2 * n], atol=1e-12)
    spec = np.abs(np.fft.rfft(steady[:n]))
    assert set(np.flatnonzero(spec > 1e-9 * spec.max())) == set(exc.lines)
    assert exc.frequencies_hz[0] == pytest.approx(2.0) and exc.frequencies_hz[-1] == 60.0
    flat = spec[exc.lines]
    assert flat.max() / flat.min() == pytest.approx(1.0, abs=1e-9)
    # The reference r obeys kp r + kd ṙ = e line by line (ṙ from the spectrum: jω R).
    R = np.fft.rfft(exc.reference[n : 2 * n])[exc.lines]
    w = 2 * np.pi * exc.frequencies_hz
    np.testing.assert_allclose((cfg.kp + 1j * w * cfg.kd) * R, np.fft.rfft(steady[:n])[exc.lines],
                               rtol=1e-9)  # fmt: skip


def test_a_tight_guard_scales_the_amplitude_down() -> None:
    cfg = ExcitationConfig(torque_amplitude_nm=1.0, tip_guard_m=0.01)
    exc = design_excitation(cfg, FlexLinkModel(None, 5))
    assert exc.scale < 1.0
    # The guard keeps a factor 2 for the fade-in transient.
    assert exc.predicted["tip_deflection_m"] == pytest.approx(0.005, rel=1e-9)
    assert np.max(np.abs(exc.torque)) <= 1.0 * exc.scale + 1e-12


@pytest.mark.parametrize(
    ("field", "value"),
    [("f_max_hz", 450.0), ("torque_amplitude_nm", 2.0), ("periods", 2), ("kd", 0.0)],
)
def test_bad_excitation_names_the_field(field: str, value: float) -> None:
    with pytest.raises(ValidationError) as info:
        ExcitationConfig(**{field: value})
    locs = {e["loc"][0] if e["loc"] else "" for e in info.value.errors()}
    # Field-level bounds name the field; the band check (f_max vs rate) says it in the text.
    assert field in locs or field in str(info.value)


def test_frf_of_a_noise_free_linear_run_is_the_exact_zoh_response() -> None:
    """Drive the rig's exact sampled model (scipy's ZOH discretisation, one period of delay)
    with the designed excitation through the weak PD, estimate, and compare with the model's
    FRF C(zI − Φ)⁻¹Γ z⁻¹ on every line: equal to round-off in steady state."""
    model = FlexLinkModel(None, 5)
    cfg = ExcitationConfig(periods=3)
    exc = design_excitation(cfg, model)
    c = np.vstack([model.output_matrix("hub_angle"), model.output_matrix("strain")])
    phi, gam, *_ = signal.cont2discrete((model.A, model.B, c, np.zeros((4, 1))), T, "zoh")
    x = np.zeros(model.n_states)
    u_prev = 0.0
    n_s = exc.t.size
    y = np.zeros((n_s, 4))
    u = np.zeros(n_s)
    theta_prev = 0.0
    for k in range(n_s):
        y[k] = c @ x
        rate = (y[k, 0] - theta_prev) / T if k else 0.0
        theta_prev = y[k, 0]
        r = exc.reference[k]
        r_rate = (exc.reference[min(k + 1, n_s - 1)] - exc.reference[max(k - 1, 0)]) / (2 * T)
        u[k] = cfg.kp * (r - y[k, 0]) + cfg.kd * (r_rate - rate)
        x = phi @ x + gam[:, 0] * u_prev  # one period of transport delay
        u_prev = u[k]
    names = ("hub_angle", "strain_0", "strain_1", "strain_2")
    frf = estimate_frf(
        exc.reference, u, {n: y[:, j] for j, n in enumerate(names)}, rate_hz=RATE_HZ,
        samples_per_period=cfg.samples_per_period, lines=exc.lines, discard_periods=1,
    )  # fmt: skip
    z = np.exp(2j * np.pi * frf.frequencies_hz * T)
    eye = np.eye(model.n_states)
    exact = np.array([c @ np.linalg.solve(zk * eye - phi, gam[:, 0]) / zk for zk in z]).T
    # What is left of the fade-in's transient after one period is the only error: below 1e-3
    # of |G| on most lines, a few % only near the outputs' antiresonances where |G| is tiny.
    rel = np.abs(frf.G - exact) / np.abs(exact)
    assert np.median(rel) < 1e-3
    assert np.percentile(rel, 95) < 1e-2
    assert np.median(frf.coherence) > 0.9999 and np.all(frf.coherence > 0.98)
    assert np.all(frf.coherence_u > 0.9999)  # the torque is all excitation (no noise here)
