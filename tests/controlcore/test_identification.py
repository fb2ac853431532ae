"""Identifying the servo-held rig from vibration peaks (PHYSICS.md §4, lab 1)."""

from __future__ import annotations

import numpy as np
import pytest

from controlcore.analysis import amplitude_spectrum, find_peaks
from controlcore.identification import fit_servo_rig, servo_frequencies_hz
from controlcore.model import FlexLinkModel
from controlcore.params import FlexLinkParams
from controlcore.simulate import simulate


def test_exact_frequencies_give_back_the_parameters() -> None:
    truth = FlexLinkParams(hub_inertia=0.0131)
    fit = fit_servo_rig(servo_frequencies_hz(truth, 26.0)[:3])
    assert fit.hub_inertia == pytest.approx(0.0131, rel=1e-6)
    assert fit.stiffness == pytest.approx(26.0, rel=1e-6)


def test_the_papers_fft_peaks_fit_physics_md_section_4() -> None:
    fit = fit_servo_rig([1.98, 8.6, 19.07])
    # PHYSICS.md: I_h ≈ 0.0125–0.014 kg·m², stiffness ≈ 24–27 N·m/rad, 1.94 / 8.77 / 17.6 Hz.
    assert 0.0125 * 0.98 <= fit.hub_inertia <= 0.014
    assert 24.0 <= fit.stiffness <= 27.0
    np.testing.assert_allclose(fit.predicted_hz, [1.94, 8.77, 17.6], rtol=0.01)
    assert fit.params().hub_inertia == fit.hub_inertia


def test_fit_from_a_simulated_fft() -> None:
    """Ring the servo-held beam, take the FFT of the encoder angle, fit the peaks."""
    truth = FlexLinkParams(hub_inertia=0.0125)
    model = FlexLinkModel(truth, 6)
    k, c = 25.0, 0.05

    def servo(t, m):  # hub position servo with a short kick at the start
        return -k * m.hub_angle - c * m.hub_rate + (4.0 if t < 0.02 else 0.0)

    res = simulate(model, servo, None, 20.0)
    # The encoder sees all three modes (gauge 1 barely sees mode 2); 1 Hz separation drops the
    # window's side lobes next to the big first peak.
    spectrum = amplitude_spectrum(res.measured_angle, 1e-3, pad=4)
    peaks = find_peaks(spectrum, 3, min_hz=0.5, min_separation_hz=1.0)
    measured = [p.frequency_hz for p in peaks]
    fit = fit_servo_rig(measured, damping=c, n_modes=6)
    # 20 s of data: 0.05 Hz bins; the peak refinement gets well under a bin.
    assert fit.hub_inertia == pytest.approx(0.0125, rel=0.05)
    assert fit.stiffness == pytest.approx(25.0, rel=0.05)


def test_needs_two_valid_peaks() -> None:
    with pytest.raises(ValueError, match="at least two"):
        fit_servo_rig([2.0])
    with pytest.raises(ValueError, match="positive"):
        fit_servo_rig([2.0, float("nan")])
