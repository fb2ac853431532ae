"""Clamped-free mode shapes against the numbers recomputed in PHYSICS.md §2."""

from __future__ import annotations

import numpy as np
import pytest

from controlcore.modes import (
    MAX_MODES,
    ClampedFreeModes,
    _gauss_legendre_panels,
    clamped_free_eigenvalues,
)
from controlcore.params import FlexLinkParams


def test_eigenvalues_match_the_characteristic_equation() -> None:
    lam = np.array(clamped_free_eigenvalues(MAX_MODES))
    np.testing.assert_allclose(lam[:4], [1.875104, 4.694091, 7.854757, 10.995541], atol=1e-6)
    # 1 + cos λ cosh λ = 0, written scaled so that large λ stays meaningful.
    np.testing.assert_allclose(np.cos(lam) + 1 / np.cosh(lam), 0.0, atol=1e-13)
    # Asymptote (2i − 1)π/2 for high modes.
    assert abs(lam[-1] - (2 * MAX_MODES - 1) * np.pi / 2) < 1e-12


def test_clamped_free_frequencies_match_table_1(paper_params: FlexLinkParams) -> None:
    modes = ClampedFreeModes(1.0, 3)
    omega = modes.frequencies(paper_params.flexural_rigidity, paper_params.linear_density)
    # The brief asks 0.1 %; the recomputed values agree to 1e-6 relative.
    np.testing.assert_allclose(omega, [16.1725, 101.3512, 283.7862], rtol=1e-3)
    np.testing.assert_allclose(omega, [16.17247, 101.35116, 283.78618], rtol=1e-6)


def test_integrals_and_root_curvature_match_physics_md() -> None:
    m = ClampedFreeModes(1.0, 3)
    np.testing.assert_allclose(m.alpha, 0.25, rtol=1e-10)  # αᵢ = L/4 with φᵢ(L) = ±1
    np.testing.assert_allclose(m.mu, [0.391496, 0.216968, 0.127213], rtol=1e-4)
    np.testing.assert_allclose(m.gamma, [0.284413, 0.045383, 0.016208], rtol=1e-4)
    np.testing.assert_allclose(m.root_curvature, [3.516015, 22.034492, 61.697214], rtol=1e-4)
    # Identity γᵢ = φᵢ''(0)·L⁴/(βᵢL)⁴ (PHYSICS.md §2): an independent check of both.
    np.testing.assert_allclose(m.gamma, m.root_curvature / m.beta_l**4, rtol=1e-10)


def test_tip_normalisation_and_boundary_conditions() -> None:
    m = ClampedFreeModes(1.0, MAX_MODES)
    signs = np.where(np.arange(MAX_MODES) % 2 == 0, 1.0, -1.0)
    np.testing.assert_allclose(m.shape([1.0])[:, 0], signs, atol=1e-12)
    np.testing.assert_allclose(m.shape([0.0])[:, 0], 0.0, atol=1e-12)  # φ(0) = 0
    np.testing.assert_allclose(m.shape([0.0], 1)[:, 0], 0.0, atol=1e-9)  # φ'(0) = 0
    # φ''(L) = φ'''(L) = 0; scaled by βᵢ² and βᵢ³ because those are the derivatives' sizes.
    np.testing.assert_allclose(m.shape([1.0], 2)[:, 0] / m.beta**2, 0.0, atol=1e-12)
    np.testing.assert_allclose(m.shape([1.0], 3)[:, 0] / m.beta**3, 0.0, atol=1e-12)


def test_twenty_modes_stay_orthogonal() -> None:
    m = ClampedFreeModes(1.0, MAX_MODES)
    x, w = _gauss_legendre_panels(1.0)
    phi = m.shape(x)
    gram = (phi * w) @ phi.T / 0.25  # αᵢ = L/4 on the diagonal
    # The textbook form loses all digits past mode ~10; the stable form keeps 1e-8 (brief).
    assert np.abs(gram - np.eye(MAX_MODES)).max() < 1e-8
    # Stiffness orthogonality too: ∫φᵢ''φⱼ'' = (βᵢ⁴) αᵢ δᵢⱼ.
    curv = m.shape(x, 2)
    kgram = (curv * w) @ curv.T / (0.25 * np.outer(m.beta**2, m.beta**2))
    assert np.abs(kgram - np.eye(MAX_MODES)).max() < 1e-8


def test_curvature_zeros_of_mode_four_are_the_gauge_positions() -> None:
    m = ClampedFreeModes(1.0, 4)
    np.testing.assert_allclose(m.curvature_zeros(4), [0.094436, 0.355912, 0.641662], atol=1e-6)


@pytest.mark.parametrize("n", [0, 21])
def test_mode_count_is_bounded(n: int) -> None:
    with pytest.raises(ValueError, match="n_modes"):
        ClampedFreeModes(1.0, n)
