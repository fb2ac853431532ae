"""Input shapers: the impulse trains, the mode they are designed for, and a closed-loop move."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controlcore.controllers import make_controller
from controlcore.estimation import Estimator
from controlcore.margins import closed_loop_mode
from controlcore.model import FlexLinkModel
from controlcore.references import Reference, Shaped, Step
from controlcore.shaping import (
    design_shaper,
    ei_shaper,
    first_system_mode,
    residual_vibration,
    shaper_from_model,
    zv_shaper,
    zvd_shaper,
    zvdd_shaper,
)
from controlcore.simrig import SimRigConfig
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
    (58.8 rad/s, ζ 0.014). The shaper's impulses must sit where that closed-loop pole s says,
    read here off the loop's eigenvalues (not from the shaper's own formulas): the second
    impulse at the damped half period π/Im s, amplitude ratio e^{π Re s / Im s}; the old
    hub-free design leaves 39-62 % of that pole's vibration."""
    from controlcore.controllers.choice import ControllerChoice
    from controlcore.margins import closed_loop, closed_loop_mode
    from controlcore.references import StepSpec

    design, truth = FlexLinkModel(n_modes=3), FlexLinkModel(n_modes=5)
    ctrl = ControllerChoice(name="strain_feedback").build(design, 1e-3)
    w, z = closed_loop_mode(truth, ctrl, 1000.0, 0.0)
    assert 80.0 < w < 120.0 and 0.1 < z < 0.25
    lam = closed_loop(truth, ctrl.linear_form(), 1e-3, 0.0).eigenvalues()
    s_all = np.log(lam[np.abs(lam) > 1e-9].astype(complex)) / 1e-3
    pole = s_all[np.argmin(np.abs(s_all - complex(-z * w, w * math.sqrt(1 - z * z))))]
    assert abs(pole) == pytest.approx(w, rel=1e-9)  # the mode is a pole of the loop
    for kind in ("zv", "zvd"):
        closed = shaper_from_model(truth, kind, controller=ctrl)
        assert closed.times[1] == pytest.approx(math.pi / pole.imag, rel=1e-9)
        ratio = closed.amplitudes[1] / closed.amplitudes[0]
        k = math.exp(math.pi * pole.real / pole.imag)
        assert ratio == pytest.approx(k if kind == "zv" else 2 * k, rel=1e-9)
        hub_free = shaper_from_model(truth, kind)
        assert hub_free.residual_vibration(w, z) > 0.35  # measured 0.62 (ZV), 0.39 (ZVD)
    ref = StepSpec(amplitude=1.0, shaper="zv").build(truth, controller=ctrl)
    assert ref.shaper.omega == pytest.approx(w)


def test_zvdd_and_ei_match_their_undamped_closed_forms() -> None:
    """Undamped, at a frequency ratio r: V_zvdd = |cos(πr/2)|³; the EI with tolerance V has
    amplitudes ((1+V)/4, (1−V)/2, (1+V)/4) at 0, T/2, T (Singer & Seering), residual V at
    r = 1 and zeros where cos(πr) = −(1−V)/(1+V), r = 1 ± 0.1400 for V = 5 %."""
    w = 50.0
    zvdd, ei = zvdd_shaper(w), ei_shaper(w)
    for r in (0.7, 0.9, 1.0, 1.2, 1.35):
        assert zvdd.residual_vibration(r * w, 0.0) == pytest.approx(
            abs(math.cos(math.pi * r / 2)) ** 3, abs=1e-12
        )
    v = 0.05
    assert ei.amplitudes == pytest.approx(((1 + v) / 4, (1 - v) / 2, (1 + v) / 4), abs=1e-9)
    period = 2 * math.pi / w
    assert ei.times == pytest.approx((0.0, period / 2, period), abs=1e-12)
    assert ei.residual_vibration(w, 0.0) == pytest.approx(v, abs=1e-9)
    delta = math.acos(-(1 - v) / (1 + v)) / math.pi - 1.0
    assert abs(delta) == pytest.approx(0.1400, abs=1e-4)
    for r in (1 - abs(delta), 1 + abs(delta)):
        assert ei.residual_vibration(r * w, 0.0) < 1e-9
    # damped: still exact zeros either side, 5 % at the design point, positive impulses
    eid = ei_shaper(w, 0.16)
    assert eid.residual_vibration(w, 0.16) == pytest.approx(v, abs=1e-9)
    assert min(eid.amplitudes) > 0 and sum(eid.amplitudes) == pytest.approx(1.0, abs=1e-12)
    assert min(eid.residual_vibration(w * r, 0.16) for r in np.linspace(0.7, 1.0, 301)) < 1e-3

    # the robust shapers are wider than ZVD: under 5 % over a larger frequency range
    def band(shaper) -> float:
        rs = np.linspace(0.5, 1.5, 1001)
        ok = rs[[shaper.residual_vibration(r * w, 0.0) <= v + 1e-12 for r in rs]]
        return float(ok.max() - ok.min())

    assert band(zvd_shaper(w)) < band(zvdd) and band(zvd_shaper(w)) < band(ei)


def test_residual_vibration_is_the_rms_in_the_band_after_the_move() -> None:
    """A 15 Hz ringing of 2 mm amplitude after t = 1 s has an rms of 2/√2 mm in the 8-40 Hz
    band (a 4th-order Butterworth passes 15 Hz at |H| = 0.9999); a 1 Hz swing of 50 mm and a
    120 Hz one of 1 mm are outside it (|H| ≈ 4e-5 and 4e-4, forwards and backwards squared)."""
    t = np.arange(4000) * 1e-3
    ring = np.where(t >= 1.0, 2e-3 * np.sin(2 * np.pi * 15.0 * (t - 1.0)), 0.0)
    slow = 0.05 * np.sin(2 * np.pi * 1.0 * t) + 1e-3 * np.sin(2 * np.pi * 120.0 * t)
    got = residual_vibration(t, ring + slow, 1.5, 2.0)
    assert got == pytest.approx(2e-3 / math.sqrt(2), rel=2e-3)
    assert residual_vibration(t, slow, 1.5, 2.0) < 2e-5
    with pytest.raises(ValueError, match="no samples"):
        residual_vibration(t, ring, 10.0)


def _tip_after_step(name: str, shaper, payload_kg: float) -> tuple[np.ndarray, np.ndarray]:
    """True tip deflection of a 1.57 rad step on the realistic sim rig: 1 ms delay, 4096-count
    encoder, 5 mV gauge noise, seed 0; the controller and the shaper designed on the nominal
    rig (the payload is unknown to both)."""
    design = FlexLinkModel(n_modes=3)
    rig = (
        SimRigConfig()
        .updated({"delay_s": 1e-3, "gauge_noise_v": 0.005, "payload_mass": payload_kg, "seed": 0})
        .build(1000.0, "virtual")
    )
    rig.configure()
    rig.activate()
    ctrl = make_controller(name, model=design, delay_s=1e-3)
    est = Estimator(design, 1e-3)
    ref = Step(1.57) if shaper is None else Shaped(Step(1.57), shaper)
    c_tip = rig.model.output_matrix("tip_deflection")[0]
    tip, peak = [], 0.0
    for _ in range(3000):
        r = rig.read()
        tip.append(c_tip @ rig.true_state)
        tau = ctrl.update(est.update(r), ref.evaluate(r.t))
        peak = max(peak, abs(tau))
        rig.write(tau)
        rig.advance(1e-3)
    assert peak < rig.params.torque_limit  # no saturation
    return np.arange(3000) * 1e-3, np.asarray(tip)


@pytest.mark.parametrize(
    ("payload_kg", "at_least"),
    # Measured (README): ZV 50 / 54 %, ZVD 64 / 72 %, ZVDD 66 / 78 %, EI 69 / 79 % nominal /
    # with 50 g. Bounds 5 points under the measurement (another noise seed moves them ~2).
    [(0.0, {"zv": 0.45, "zvd": 0.59, "zvdd": 0.61, "ei": 0.64}),
     (0.05, {"zv": 0.49, "zvd": 0.67, "zvdd": 0.73, "ei": 0.74})],
)  # fmt: skip
def test_the_shapers_cut_joint_pds_residual_vibration(payload_kg: float, at_least: dict) -> None:
    """Issue 24: residual vibration as a control engineer measures it, the rms of the true tip
    deflection in 8-40 Hz for 1.5 s after the move (all runs from the same instant: the end of
    the slowest shaper, the ZVDD's 1.5 periods), each shaper designed on the nominal loop's
    first flexible mode (94.6 rad/s, ζ 0.163 at 1 ms). With a 50 g payload unknown to the
    design the mode moves to 76.4 rad/s, -19 %: the robust shapers hold up better."""
    truth = FlexLinkModel(n_modes=5)
    ctrl = make_controller("joint_pd", model=FlexLinkModel(n_modes=3), delay_s=1e-3)
    w, z = closed_loop_mode(truth, ctrl, 1000.0, 1e-3)
    assert w == pytest.approx(94.6, abs=0.1)
    shapers = {k: design_shaper(k, w, z) for k in at_least}
    after = max(s.delay for s in shapers.values())
    t, plain_tip = _tip_after_step("joint_pd", None, payload_kg)
    plain = residual_vibration(t, plain_tip, after)
    assert plain > 5e-4  # the unshaped step really rings in the band (0.7-1.2 mm rms)
    cut = {}
    for kind, shaper in shapers.items():
        cut[kind] = 1.0 - residual_vibration(t, _tip_after_step("joint_pd", shaper, payload_kg)[1],
                                             after) / plain  # fmt: skip
        assert cut[kind] >= at_least[kind], (kind, cut)
    assert cut["zvd"] > cut["zv"]  # the derivative constraint pays off on a damped mode
