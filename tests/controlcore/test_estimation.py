"""Gauge placement, modal recovery and spill-over (PHYSICS.md §7), sensors and rates."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controlcore.estimation import (
    Estimator,
    FilteredDerivative,
    GaugeDecoupler,
    SingularPlacementError,
    optimal_gauge_positions,
)
from controlcore.model import FlexLinkModel
from controlcore.params import FlexLinkParams
from controlcore.plant import Plant
from controlcore.sensors import Encoder, StrainGauges, saturate
from controlcore.signals import DeviceStatus, Reading


def test_placement_at_the_zeros_of_the_fourth_mode_curvature(paper_params) -> None:
    np.testing.assert_allclose(
        optimal_gauge_positions(paper_params, 3), [0.0944, 0.3559, 0.6417], atol=5e-5
    )


def test_decoupling_matrix_condition_number(paper_params) -> None:
    dec = GaugeDecoupler(paper_params)
    assert dec.condition_number == pytest.approx(16.1, abs=0.05)


def test_singular_placement_is_refused(paper_params) -> None:
    with pytest.raises(SingularPlacementError, match="singular"):
        GaugeDecoupler(paper_params, positions=[0.2, 0.2, 0.5])
    with pytest.raises(ValueError, match="on the beam"):
        GaugeDecoupler(paper_params, positions=[0.2, 0.4, 1.2])


def test_exact_modal_recovery_from_a_three_mode_plant(model3) -> None:
    dec = GaugeDecoupler(model3.params)
    q = np.array([0.08, -0.01, 0.002])
    strains = model3.strain_matrix() @ q
    np.testing.assert_allclose(dec.modal(strains), q, rtol=1e-12)


def test_spillover_of_a_ten_mode_plant_is_measured() -> None:
    """Modes 5..10 leak into q̂; mode 4 does not (the gauges sit on its curvature zeros)."""
    model = FlexLinkModel(n_modes=10)
    dec = GaugeDecoupler(model.params)
    S = model.strain_matrix()  # (3, 10)
    leak = dec.estimator_matrix @ S[:, 3:]  # q̂ per unit of modes 4..10
    # Mode 4: blind by construction, up to the 6-digit rounding of the paper's positions.
    assert np.abs(leak[:, 0]).max() < 1e-4
    spill = np.abs(leak[:, 1:]).max()
    # Modes 5..10 are seen with large gains (metres of q̂ per metre of qₖ); their amplitudes
    # are tiny, so what matters is the error on a real motion, below.
    assert 1.0 < spill < 500, spill
    plant = Plant(model, 1e-3)
    plant.reset(0.0, [0.0] * 10)
    errors, peaks = [], []
    for k in range(1500):
        s = plant.step(2.0 if k < 100 else 0.0)
        q_true = s[1:11]
        errors.append(np.abs(dec.modal(S @ q_true) - q_true[:3]))
        peaks.append(np.abs(q_true[:3]))
    relative = np.max(errors, axis=0) / np.max(peaks, axis=0)
    # Measured on a 2 N·m, 0.1 s torque pulse: 0.27 %, 1.2 %, 10 % of each mode's peak.
    assert relative[0] < 0.01 and relative[1] < 0.03 and relative[2] < 0.2, relative


def test_encoder_quantises_to_counts() -> None:
    enc = Encoder(4096)
    assert enc.counts(enc.resolution * 10.4) == 10
    assert enc.angle(enc.counts(1.0)) == pytest.approx(1.0, abs=enc.resolution)
    assert enc.counts(-enc.resolution * 0.5) == -1  # floor, as a counter does


def test_strain_gauge_chain_round_trips_and_clips(paper_params) -> None:
    gauges = StrainGauges(paper_params, offset_v=[0.01, -0.02, 0.0], noise_v=0.0)
    strains = np.array([300e-6, -150e-6, 20e-6])
    volts = gauges.to_volts(strains)
    np.testing.assert_allclose(gauges.to_strain(volts), strains, atol=gauges.lsb / 1000)
    assert not gauges.clipped(volts)
    big = gauges.to_volts(np.array([0.05, 0.0, 0.0]))
    assert gauges.clipped(big)
    assert big[0] == pytest.approx(paper_params.adc_range - gauges.lsb)


def test_gauge_noise_is_seeded(paper_params) -> None:
    a = StrainGauges(paper_params, noise_v=0.01, seed=7)
    b = StrainGauges(paper_params, noise_v=0.01, seed=7)
    c = StrainGauges(paper_params, noise_v=0.01, seed=8)
    x = np.zeros(3)
    va, vb, vc = a.to_volts(x), b.to_volts(x), c.to_volts(x)
    np.testing.assert_array_equal(va, vb)
    assert not np.array_equal(va, vc)
    assert 0 < np.abs(va).max() < 0.1


def test_saturation_and_non_finite_torque() -> None:
    assert saturate(7.0, 5.0) == 5.0
    assert saturate(-7.0, 5.0) == -5.0
    assert saturate(math.nan, 5.0) == 0.0
    assert saturate(math.inf, 5.0) == 0.0


def test_filtered_derivative_of_a_ramp_converges_to_its_slope() -> None:
    d = FilteredDerivative(1e-3, 300.0, 1)
    d.reset(np.zeros(1))
    out = 0.0
    for k in range(1, 200):
        out = d.update(np.array([2.0 * k * 1e-3]))[0]
    assert out == pytest.approx(2.0, rel=1e-6)


def test_estimator_reports_tip_and_moment_and_flags_bad_readings(model3) -> None:
    est = Estimator(model3, 1e-3)
    q = np.array([0.05, -0.004, 0.001])
    strains = model3.strain_matrix() @ q
    m = est.update(Reading(t=0.0, hub_angle=0.2, strains=strains))
    assert m.valid
    assert m.tip_deflection == pytest.approx(q @ [1, -1, 1])
    assert m.tip_angle == pytest.approx(0.2 + m.tip_deflection)
    assert m.root_moment == pytest.approx(
        model3.params.flexural_rigidity * (model3.modes.root_curvature @ q)
    )
    bad = est.update(Reading(t=1e-3, hub_angle=math.nan, strains=strains))
    assert not bad.valid
    stale = est.update(
        Reading(t=2e-3, hub_angle=0.2, strains=strains, status=DeviceStatus.DISCONNECTED)
    )
    assert not stale.valid


def test_rate_estimates_follow_a_real_motion() -> None:
    model = FlexLinkModel(n_modes=3)
    plant = Plant(model, 1e-3)
    est = Estimator(model, 1e-3)
    S = model.output_matrix("strain")
    enc = Encoder(FlexLinkParams().encoder_counts_per_rev)
    rates, true = [], []
    for k in range(800):
        s = plant.step(0.5 if k < 300 else -0.5)
        m = est.update(Reading(t=k * 1e-3, hub_angle=enc.angle(enc.counts(s[0])), strains=S @ s))
        rates.append(m.hub_rate)
        true.append(s[4])
    err = np.array(rates[100:]) - np.array(true[100:])
    # Measured: RMS 0.41 rad/s on a 4.9 rad/s motion, of which quantisation is only 0.02; the
    # rest is the 300 rad/s roll-off lagging the hub's own ringing at 58–297 rad/s after each
    # torque step. The bound leaves 20 % headroom over that.
    assert np.sqrt(np.mean(err**2)) < 0.1 * np.abs(true).max()
    assert np.abs(err).max() < 0.3 * np.abs(true).max()


def test_rates_use_the_measured_interval_between_readings(model3) -> None:
    """A hub turning at 2 rad/s and a beam deflecting at 0.01 m/s, read at jittered instants
    (±40 % around 1 ms) with a 25 ms stall: the Tustin rates over the measured intervals stay on
    the true slopes (a Tustin differentiator of a ramp is exact once its start-up decayed;
    0.5 % here). With the nominal 1 ms the stall alone would read as 50 rad/s. A repeated
    reading (same t) changes nothing."""
    rng = np.random.default_rng(5)
    h = 1e-3 * (1.0 + rng.uniform(-0.4, 0.4, 300))
    h[150] = 25e-3
    times = np.concatenate([[0.0], np.cumsum(h)])
    est = Estimator(model3, 1e-3)
    q_rate = np.array([0.01, 0.0, 0.0])
    S = model3.strain_matrix()
    for k, t in enumerate(times):
        m = est.update(Reading(t=float(t), hub_angle=2.0 * t, strains=S @ (q_rate * t)))
        if k > 30:
            assert m.hub_rate == pytest.approx(2.0, rel=5e-3), k
            np.testing.assert_allclose(m.modal_rate, q_rate, atol=5e-5)
    rate, modal_rate = m.hub_rate, m.modal_rate.copy()
    m = est.update(Reading(t=float(times[-1]), hub_angle=2.0 * times[-1], strains=S @ (q_rate * t)))
    assert m.hub_rate == rate and np.array_equal(m.modal_rate, modal_rate)


def test_filtered_derivative_takes_the_interval() -> None:
    d = FilteredDerivative(1e-3, 300.0, 1)
    d.reset(np.zeros(1))
    t, out = 0.0, 0.0
    for k in range(1, 300):
        h = 2e-3 if k % 2 else 0.5e-3
        t += h
        out = d.update(np.array([3.0 * t]), h)[0]
    assert out == pytest.approx(3.0, rel=1e-6)
    assert d.update(np.array([3.0 * t]), 0.0)[0] == out  # h <= 0: unchanged
