"""The offline simulator: both internal paths agree; inputs are checked."""

from __future__ import annotations

import numpy as np
import pytest

from controlcore.model import FlexLinkModel
from controlcore.params import FlexLinkParams
from controlcore.simulate import simulate


def _strain_pd(t, m, kp=3.0, kv=1.2, g=1.0, target=1.57):
    return -kp * (m.hub_angle - target) - kv * m.hub_rate + g * m.root_moment


def test_fast_path_equals_the_general_path_sample_by_sample() -> None:
    # A 32-bit ADC makes the general path's quantisation negligible, so the two must agree.
    model = FlexLinkModel(FlexLinkParams(adc_bits=32), 5)
    fast = simulate(model, _strain_pd, None, 2.0)
    general = simulate(model, _strain_pd, None, 2.0, adc=True)
    assert fast.meta["path"] == "linear" and general.meta["path"] == "general"
    np.testing.assert_allclose(fast.hub_angle, general.hub_angle, atol=1e-7)
    np.testing.assert_allclose(fast.tip_deflection, general.tip_deflection, atol=1e-7)
    np.testing.assert_allclose(fast.modal_estimate, general.modal_estimate, atol=1e-7)
    np.testing.assert_allclose(fast.torque, general.torque, atol=1e-5)
    # what the controller saw, logged by both paths
    np.testing.assert_allclose(fast.hub_rate_estimate, general.hub_rate_estimate, atol=1e-7)
    np.testing.assert_allclose(
        fast.root_moment_estimate, general.root_moment_estimate, rtol=1e-6, atol=1e-6
    )
    np.testing.assert_allclose(fast.torque_requested, general.torque_requested, atol=1e-5)
    assert fast.hub_rate_estimate.shape == fast.t.shape
    # requested torque is the law before saturation: kp·1.57 = 4.71 N·m against a 2 N·m cap
    capped = simulate(model, _strain_pd, None, 0.05, torque_limit=2.0)
    assert capped.torque_requested[0] == pytest.approx(4.71)
    assert capped.torque[0] == 2.0


def test_constant_torque_spins_the_rigid_body() -> None:
    model = FlexLinkModel(FlexLinkParams(hub_friction=0.0), 3)
    res = simulate(model, 0.1, None, 1.0)
    # θ(1 s) ≈ ½ τ/J t² for the rigid part; the beam's flexing averages out to ~1 %.
    assert res.hub_angle[-1] == pytest.approx(
        0.5 * 0.1 / model.M[0, 0] * (1.0 - 1e-3) ** 2, rel=0.02
    )
    assert np.all(res.torque == 0.1)


def test_open_loop_profile_callable_and_saturation() -> None:
    model = FlexLinkModel(n_modes=3)
    res = simulate(model, lambda t, m: 50.0 if t < 0.1 else 0.0, None, 0.5)
    assert res.torque.max() == pytest.approx(model.params.torque_limit)  # saturated at 5 N·m
    assert res.torque[-1] == 0.0
    assert res.strains.shape == (500, 3) and res.modal.shape == (500, 3)


def test_strain_feedback_reaches_the_step_from_gauge_signals() -> None:
    res = simulate(FlexLinkModel(n_modes=5), _strain_pd, None, 3.0)
    assert res.hub_angle[-1] == pytest.approx(1.57, abs=2e-3)  # one encoder count is 1.5 mrad
    assert np.abs(res.tip_deflection[-500:]).max() < 1e-3


def test_nan_from_the_controller_becomes_zero_torque() -> None:
    res = simulate(FlexLinkModel(n_modes=3), lambda t, m: float("nan"), None, 0.1)
    assert np.all(res.torque == 0.0)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"duration": -1.0}, "duration"),
        ({"duration": float("inf")}, "duration"),
        ({"dt": 0.0}, "dt"),
        ({"dt": 2.0, "duration": 1.0}, "dt"),
    ],
)
def test_bad_arguments(kwargs, message) -> None:
    args = {"duration": 1.0, "dt": 1e-3} | kwargs
    with pytest.raises(ValueError, match=message):
        simulate(FlexLinkModel(n_modes=3), 0.0, None, **args)


def test_controller_type_is_checked() -> None:
    with pytest.raises(TypeError, match="controller"):
        simulate(FlexLinkModel(n_modes=3), "pd", None, 0.1)  # type: ignore[arg-type]
