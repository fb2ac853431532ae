"""Input shapers: the impulse trains, the mode they are designed for, and a closed-loop move."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controlcore.controllers import make_controller
from controlcore.model import FlexLinkModel
from controlcore.references import Reference, Shaped, Step
from controlcore.shaping import first_system_mode, shaper_from_model, zv_shaper, zvd_shaper
from controlcore.simulate import simulate


def test_zv_and_zvd_cancel_their_design_mode() -> None:
    w, z = 58.8, 0.014
    for shaper in (zv_shaper(w, z), zvd_shaper(w, z)):
        assert sum(shaper.amplitudes) == pytest.approx(1.0, abs=1e-12)
        assert shaper.times[0] == 0.0
        # Exact cancellation at the design point, up to round-off.
        assert shaper.residual_vibration(w, z) < 1e-12
    half = math.pi / (w * math.sqrt(1 - z * z))
    assert zv_shaper(w, z).delay == pytest.approx(half)
    assert zvd_shaper(w, z).delay == pytest.approx(2 * half)


def test_zvd_is_robust_to_a_frequency_error_where_zv_is_not() -> None:
    w = 20.0
    zv, zvd = zv_shaper(w), zvd_shaper(w)
    # Undamped theory: V_zv = |cos(πr/2)|, V_zvd = cos²(πr/2) at a frequency ratio r;
    # at r = 1.2: 0.309 and 0.095.
    assert zv.residual_vibration(1.2 * w, 0.0) == pytest.approx(0.309, abs=1e-3)
    assert zvd.residual_vibration(1.2 * w, 0.0) == pytest.approx(0.0955, abs=1e-3)


def test_the_default_mode_is_the_first_system_mode(model3: FlexLinkModel) -> None:
    w, z = first_system_mode(model3)
    # |λ| of the damped eigenvalue: hub friction is not proportional damping, so it differs
    # from the undamped system frequency by ~1e-4 (relative).
    assert w == pytest.approx(model3.system_omegas[0], rel=1e-3)
    # Light damping: hub friction and ζ = 0.001 on the modes give ζ ≈ 0.014.
    assert 0.001 < z < 0.05
    s = shaper_from_model(model3, "zv")
    assert s.omega == pytest.approx(w) and s.zeta == pytest.approx(z)


def test_a_stiff_hub_servo_moves_the_mode_to_the_clamped_free_one(model3: FlexLinkModel) -> None:
    w_soft, _ = first_system_mode(model3, hub_stiffness=0.5, hub_damping=0.1)
    w_stiff, _ = first_system_mode(model3, hub_stiffness=1e5, hub_damping=1.0)
    # Hub clamped: the first clamped-free ω₁ = 16.17 rad/s; 1e5 N·m/rad is stiff enough to land
    # within 1 %. A soft servo leaves the hub nearly free: close to the 58.8 rad/s system mode.
    assert w_stiff == pytest.approx(model3.clamped_free_omegas[0], rel=0.01)
    assert w_soft == pytest.approx(model3.system_omegas[0], rel=0.1)


@pytest.mark.parametrize("kind", ["zv", "zvd"])
def test_shaping_removes_most_of_the_residual_vibration_of_a_move(
    kind: str, model3: FlexLinkModel
) -> None:
    """A 0.15 rad move with the hub on a stiff PD servo: the beam rings at the closed-loop mode
    (≈ 12.9 rad/s, ζ ≈ 0.08). The shaper designed on the 3-mode model for that loop must cut
    the residual tip vibration on the 5-mode truth by at least 80 % (measured: ≈ 97 %)."""
    truth = FlexLinkModel(n_modes=5)
    kp, kd = 30.0, 1.0
    base = Step(0.15)
    shaped = Shaped(base, shaper_from_model(model3, kind, hub_stiffness=kp, hub_damping=kd))

    def residual(ref: Reference) -> float:
        ctrl = make_controller("joint_pd", model=model3, kp=kp, kd=kd)
        res = simulate(truth, ctrl, ref, 3.0)
        after = res.t > ref.end_time + 0.5  # residual: from half a second after the move ends
        return float(np.sqrt(np.mean(res.tip_deflection[after] ** 2)))

    plain, with_shaper = residual(base), residual(shaped)
    assert plain > 5e-3  # the unshaped move really rings (≈ 18 mm rms): the test can fail
    assert with_shaper <= 0.2 * plain


def test_shaper_designed_on_the_active_closed_loop() -> None:
    """Issue 12 item 7: under the default strain feedback the first flexible mode is the
    closed loop's (≈ 99.7 rad/s, ζ ≈ 0.17, from controlcore.margins), not the hub-free one
    (58.8 rad/s, ζ 0.014). Designed there, ZV and ZVD leave at most 20 % / 10 % of that
    mode's vibration (here ~0); the old hub-free design leaves 39-62 % of it."""
    from controlcore.controllers.choice import ControllerChoice
    from controlcore.margins import closed_loop_mode
    from controlcore.references import StepSpec

    design, truth = FlexLinkModel(n_modes=3), FlexLinkModel(n_modes=5)
    ctrl = ControllerChoice(name="strain_feedback").build(design, 1e-3)
    w, z = closed_loop_mode(truth, ctrl, 1000.0, 0.0)
    assert 80.0 < w < 120.0 and 0.1 < z < 0.25
    for kind, bound in (("zv", 0.2), ("zvd", 0.1)):
        closed = shaper_from_model(truth, kind, controller=ctrl)
        assert closed.omega == pytest.approx(w) and closed.zeta == pytest.approx(z)
        left = closed.residual_vibration(w, z)
        assert left <= bound and left < 1e-9  # exact at the design point
        hub_free = shaper_from_model(truth, kind)
        assert hub_free.residual_vibration(w, z) > 0.35  # measured 0.62 (ZV), 0.39 (ZVD)
    ref = StepSpec(amplitude=1.0, shaper="zv").build(truth, controller=ctrl)
    assert ref.shaper.omega == pytest.approx(w)
