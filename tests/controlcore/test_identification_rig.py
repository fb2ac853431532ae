"""Identification on the simulated rig: accuracy, interval coverage, and adopting the result.

The truth is the rig's own 5-mode model: its eigenvalues (numpy), which agree with the
20-mode reference of docs/physics.md (58.8435, 137.5992, 297.0498 rad/s) to 1e-4. Each run is
the default experiment (6 periods of 10 s = 60 s, 2–60 Hz, 0.2 N·m) on the loop engine with the
sim rig's 1 ms delay, 4096-count encoder, 16-bit ADC and 5 mV rms gauge noise.

The 20-repeat calibration (each 95 % interval covers ωᵢ in ≥ 17 of 20) takes ~80 s, so it runs
when FLEXLAB_LONG_TESTS=1; the regular suite checks 3 repeats. Measured (20 seeds, 1..20):
ω₁, ω₂, ω₃ covered 19, 19, 19 times; ζ₁, ζ₂, ζ₃ 20, 20, 17.
An unknown payload, adopting it and redesigning are checked with lab 4's numbers
(test_identification_lab4.py).
"""

from __future__ import annotations

import os

import numpy as np
import pytest

from controlcore.identification import ExcitationConfig, identify, system_modes
from controlcore.model import FlexLinkModel
from controlcore.simrig import SimRigConfig

NOISY = SimRigConfig(gauge_noise_v=0.005)
TRUTH = system_modes(FlexLinkModel(None, 5))[:3]


def test_the_truth_is_the_reference_rig() -> None:
    # The 5-mode model's modes vs the 20-mode reference of docs/physics.md (≤ 1e-4).
    np.testing.assert_allclose([w for w, _ in TRUTH], [58.8435, 137.5992, 297.0498], rtol=1e-4)


@pytest.fixture(scope="module")
def repeats() -> list:
    return [identify(ExcitationConfig(), NOISY, seed=s) for s in (1, 2, 3)]


def test_frequencies_within_half_a_percent_and_zeta1_within_20_percent(repeats) -> None:
    for ident in repeats:
        assert ident.excitation.config.duration_s <= 60.0
        w = np.array([m.omega_rad_s for m in ident.fit.modes])
        np.testing.assert_allclose(w, [t for t, _ in TRUTH], rtol=5e-3)
        assert ident.fit.modes[0].zeta == pytest.approx(TRUTH[0][1], rel=0.2)


def test_intervals_cover_the_true_frequencies(repeats) -> None:
    # 9 intervals at 95 %: ≥ 7 covered has probability 0.99 for honest intervals; intervals
    # half as wide (coverage 0.67) pass it with probability 0.38, a third as wide (0.48) 0.09.
    covered = sum(
        lo <= TRUTH[i][0] <= hi
        for ident in repeats
        for i, (lo, hi) in enumerate(m.omega_ci95 for m in ident.fit.modes)
    )
    assert covered >= 7
    # ...and the intervals are narrow enough to be worth having (< 0.05 % of ω).
    for ident in repeats:
        for m in ident.fit.modes:
            assert (m.omega_ci95[1] - m.omega_ci95[0]) / m.omega_rad_s < 5e-4


def test_the_experiment_stays_safe(repeats) -> None:
    ident = repeats[0]
    meta = ident.run_meta
    assert meta["mode"] != "FAULT"
    cfg = ident.excitation.config
    assert meta["torque_peak_nm"] <= cfg.torque_amplitude_nm * 1.1  # PD adds a little
    assert meta["hub_angle_peak_rad"] <= cfg.hub_guard_rad
    # Coherence: the gauges are explained by the excitation on most of the band.
    assert np.median(ident.frf.coherence[1:]) > 0.9


@pytest.mark.slow
@pytest.mark.timeout(1800)
@pytest.mark.skipif(os.environ.get("FLEXLAB_LONG_TESTS") != "1", reason="set FLEXLAB_LONG_TESTS=1")
def test_twenty_repeats_cover_each_frequency_17_times() -> None:
    covered = np.zeros(3, dtype=int)
    for seed in range(1, 21):
        ident = identify(ExcitationConfig(), NOISY, seed=seed)
        for i, m in enumerate(ident.fit.modes):
            lo, hi = m.omega_ci95
            covered[i] += lo <= TRUTH[i][0] <= hi
    assert np.all(covered >= 17), covered
