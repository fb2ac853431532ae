"""Margins of the sampled closed loop (issue 12 item 4), checked against an independent model.

The reference computation here does not use ``controlcore.margins``' assembly nor its delay
formula: it samples the plant with python-control at a fine step h = dt/M (``c2d``, ZOH), puts
the transport delay in as D whole fine steps, and lifts M fine steps into one controller
period. Its closed-loop eigenvalues must equal those of ``margins``' exact split-period
model. The controllers' linear forms themselves are checked against their real-time
``update`` sample by sample.
"""

from __future__ import annotations

import math

import control
import numpy as np
import pytest

from controlcore.controllers import make_controller
from controlcore.controllers.linear import LinearForm, series, static_form
from controlcore.controllers.strain_feedback import G_MAX, G_MIN, StrainFeedbackGains
from controlcore.estimation import Estimator
from controlcore.margins import closed_loop, closed_loop_mode, margins
from controlcore.model import FlexLinkModel
from controlcore.params import FlexLinkParams
from controlcore.references import Shaped, Step
from controlcore.shaping import design_shaper
from controlcore.signals import Reading, RefSample
from controlcore.simrig import SimRigConfig

DT = 1e-3


@pytest.fixture(scope="module")
def truth() -> FlexLinkModel:
    return FlexLinkModel(n_modes=5)


@pytest.fixture(scope="module")
def design() -> FlexLinkModel:
    return FlexLinkModel(n_modes=3)


def lifted_eigenvalues(
    plant: FlexLinkModel, form: LinearForm, delay_s: float, fine: int, gain: float = 1.0
) -> np.ndarray:
    """Closed-loop eigenvalues from a fine-step model: delay = D·h, h = DT/fine."""
    h = DT / fine
    D = round(delay_s / h)
    assert math.isclose(D * h, delay_s, abs_tol=1e-12), "delay must be whole fine steps"
    Cy = np.vstack([plant.output_matrix("hub_angle"), plant.output_matrix("strain")])
    sysd = control.c2d(control.ss(plant.A, plant.B, Cy, 0), h, method="zoh")
    F, G = np.asarray(sysd.A), np.asarray(sysd.B)[:, 0]
    nt = F.shape[0]
    # fine state (s, d_1..d_D), d_1 the newest command; s sees d_D (or u itself if D = 0)
    n = nt + D
    Af, Bf = np.zeros((n, n)), np.zeros(n)
    Af[:nt, :nt] = F
    if D:
        Af[:nt, nt + D - 1] = G
        Af[nt + 1 : nt + D, nt : nt + D - 1] = np.eye(D - 1)
        Bf[nt] = 1.0
    else:
        Bf[:nt] = G
    # one controller period: the command held for `fine` fine steps
    Phi_L, Gam_L = np.eye(n), np.zeros(n)
    for _ in range(fine):
        Phi_L, Gam_L = Af @ Phi_L, Af @ Gam_L + Bf
    ctrl = control.ss(form.A, form.B, form.C, form.D, DT) if form.n_states else None
    ny = Cy.shape[0]
    Ac = np.asarray(ctrl.A) if ctrl is not None else np.zeros((0, 0))
    Bc = np.asarray(ctrl.B)[:, :ny] if ctrl is not None else np.zeros((0, ny))
    Cc = np.asarray(ctrl.C)[0] if ctrl is not None else np.zeros(0)
    Dy = form.D[0, :ny]
    nz = Ac.shape[0]
    # u = gain·(Cc z + Dy Cy s);  X⁺ = Φ_L X + Γ_L u;  z⁺ = Ac z + Bc Cy s
    A = np.zeros((n + nz, n + nz))
    u_row = np.concatenate([gain * (Dy @ Cy), np.zeros(D), gain * Cc])
    A[:n, :n] = Phi_L
    A[:n] += np.outer(Gam_L, u_row)
    A[n:, :nt] = Bc @ Cy
    A[n:, n:] = Ac
    return np.linalg.eigvals(A)


def assert_same_spectrum(ours: np.ndarray, ref: np.ndarray) -> None:
    """The two spectra are the same away from 0, checked both ways (and the radii agree).

    The lifted model carries extra fine-step delay states with eigenvalue 0, and ours its
    delay line (also 0); both are left out. Every eigenvalue of either has a twin in the
    other, and they have as many: a missing or an extra pole fails. Tolerance 1e-7: both are
    exact discretisations, they differ by rounding only.
    """
    big_ours = ours[np.abs(ours) > 1e-3]
    big_ref = ref[np.abs(ref) > 1e-3]
    assert big_ours.size == big_ref.size, (big_ours.size, big_ref.size)
    for lam in big_ours:
        assert np.min(np.abs(big_ref - lam)) < 1e-7, lam
    for lam in big_ref:
        assert np.min(np.abs(big_ours - lam)) < 1e-7, lam
    assert np.max(np.abs(ours)) == pytest.approx(np.max(np.abs(ref)), abs=1e-9)


def lifted_rho(plant: FlexLinkModel, form: LinearForm, delay_s: float, gain: float = 1.0) -> float:
    """Spectral radius of the independent model at ``delay_s`` rounded to whole 20 µs steps."""
    fine = 50
    d = round(delay_s / (DT / fine)) * DT / fine
    return float(np.max(np.abs(lifted_eigenvalues(plant, form, d, fine, gain))))


CASES = [
    ("strain_feedback", {}),
    ("strain_feedback", {"estimate": "filtered"}),
    ("passivity_pid", {}),
    ("passivity_pid", {"estimate": "filtered"}),
    ("lqr", {"q_integral": 5.0}),
    ("joint_pd", {}),
]


@pytest.mark.parametrize(("name", "gains"), CASES)
@pytest.mark.parametrize(("delay_s", "fine"), [(0.0, 1), (0.00035, 20), (0.0015, 2)])
def test_closed_loop_eigenvalues_match_an_independent_fine_step_model(
    truth: FlexLinkModel,
    design: FlexLinkModel,
    name: str,
    gains: dict,
    delay_s: float,
    fine: int,
) -> None:
    ctrl = make_controller(name, model=design, delay_s=delay_s, **gains)
    form = ctrl.linear_form()
    ours = closed_loop(truth, form, DT, delay_s).eigenvalues()
    assert_same_spectrum(ours, lifted_eigenvalues(truth, form, delay_s, fine))


LINEAR_CASES = [
    *CASES,
    ("strain_feedback", {"moment_source": "gauge"}),
    ("lqr", {}),
]


@pytest.mark.parametrize(("name", "gains"), LINEAR_CASES)
@pytest.mark.parametrize("delay_s", [0.0, 0.0013])
def test_the_linear_form_is_the_real_time_update(
    design: FlexLinkModel, name: str, gains: dict, delay_s: float
) -> None:
    """300 cycles of small random encoder, gauge and reference inputs through the loop's
    Estimator and ``update``: the linear form gives the same torques to rounding (the laws
    are linear below the torque limit, and every state starts at zero on a zero reading)."""
    rng = np.random.default_rng(7)
    ctrl = make_controller(name, model=design, delay_s=delay_s, **gains)
    est = Estimator(design, DT)
    n = 300
    u = np.zeros((n, 5))
    u[1:, 0] = rng.normal(0, 1e-3, n - 1)  # [rad]
    u[1:, 1:4] = rng.normal(0, 2e-6, (n - 1, 3))  # strains
    u[1:, 4] = rng.normal(0, 1e-3, n - 1)  # [rad] reference
    torques = []
    for k in range(n):
        m = est.update(Reading(t=k * DT, hub_angle=u[k, 0], strains=u[k, 1:4].copy()))
        torques.append(ctrl.update(m, RefSample(u[k, 4])))
    assert np.max(np.abs(torques)) > 1e-2  # the inputs really moved the law
    lin = ctrl.linear_form().simulate(u)[:, 0]
    np.testing.assert_allclose(lin, torques, rtol=0, atol=1e-12)


def test_the_papers_gains_lose_stability_at_the_delays_the_issue_measured(
    truth: FlexLinkModel, design: FlexLinkModel
) -> None:
    """Issue 12: strain feedback unstable from ~0.35 ms, passivity PID from ~0.65 ms (found by
    simulation). The margins must put the edge there, and the independent model must agree
    that it is the edge: stable 2 % below it, unstable 2 % above."""
    for name, lo, hi in (("strain_feedback", 0.25e-3, 0.40e-3), ("passivity_pid", 0.5e-3, 0.7e-3)):
        ctrl = make_controller(name, model=design, estimate="filtered")
        m = margins(truth, ctrl, 1000.0, 0.0)
        assert m.stable and lo < m.delay_margin_s < hi, (name, m.delay_margin_s)
        form = ctrl.linear_form()
        for factor, stable in ((0.98, True), (1.02, False)):
            d = round(factor * m.delay_margin_s / (DT / 50)) * DT / 50
            rho = np.max(np.abs(lifted_eigenvalues(truth, form, d, 50)))
            assert bool(rho < 1.0) is stable, (name, factor, rho)
        # the gain margin is an edge too (no delay)
        for factor, stable in ((0.98, True), (1.02, False)):
            lam = lifted_eigenvalues(truth, form, 0.0, 1, gain=factor * m.gain_margin)
            assert bool(np.max(np.abs(lam)) < 1.0) is stable, (name, factor)
        # at 1 ms (our serial DAQ) the paper's loop is unstable
        assert not margins(truth, ctrl, 1000.0, 1e-3).stable


@pytest.mark.parametrize("name", ["strain_feedback", "passivity_pid", "lqr"])
@pytest.mark.parametrize("delay_s", [0.0, 0.001, 0.002])
def test_the_default_laws_keep_margins_at_the_rigs_delay(
    truth: FlexLinkModel, design: FlexLinkModel, name: str, delay_s: float
) -> None:
    """Measured: strain feedback tolerates 4.8 / 5.8 / 6.9 ms in total (gain margin 2.6 / 2.5 /
    2.4), passivity PID 5.2 / 6.3 / 7.4 ms (1.63 / 1.58 / 1.55), LQR down to a gain margin of
    1.46 at 2 ms. Asserted with room for a retune, but not for a return to the delay-free
    design (0.3-0.6 ms)."""
    ctrl = make_controller(name, model=design, delay_s=delay_s)
    m = margins(truth, ctrl, 1000.0, delay_s)
    assert m.stable
    assert m.delay_margin_s >= delay_s + 2e-3
    assert m.min_delay_s == 0.0  # nor does a faster rig than designed for break it
    assert m.gain_margin >= 1.4
    assert m.to_dict()["stable"] is True


@pytest.mark.parametrize("name", ["strain_feedback", "passivity_pid", "lqr"])
def test_the_default_laws_margins_are_edges_of_the_independent_model(
    truth: FlexLinkModel, design: FlexLinkModel, name: str
) -> None:
    """At the rig's 1 ms the reported delay and gain margins are where the independent lifted
    model (python-control c2d at 20 µs, the delay as whole fine steps) loses stability: stable
    2 % inside, unstable 2 % outside (the edges are bisected to < 0.1 %, the fine grid
    rounds the delay by ≤ 10 µs, under 0.3 % of a 4-8 ms margin)."""
    ctrl = make_controller(name, model=design, delay_s=1e-3)
    m = margins(truth, ctrl, 1000.0, 1e-3)
    form = ctrl.linear_form()
    assert m.stable and math.isfinite(m.delay_margin_s) and math.isfinite(m.gain_margin)
    assert lifted_rho(truth, form, 0.98 * m.delay_margin_s) < 1.0
    assert lifted_rho(truth, form, 1.02 * m.delay_margin_s) > 1.0
    assert lifted_rho(truth, form, 1e-3, 0.98 * m.gain_margin) < 1.0
    assert lifted_rho(truth, form, 1e-3, 1.02 * m.gain_margin) > 1.0
    assert m.stable_gain_ranges == ((m.gain_margin_low, m.gain_margin),)
    assert m.stable_delay_ranges_s == ((m.min_delay_s, m.delay_margin_s),)


@pytest.mark.parametrize(
    ("name", "k_max", "d_max"),
    # issue 24: the paper's strain feedback at 1 ms is stable for k <= 0.35; its loops lose
    # stability from 0.31 / 0.62 ms of delay (the table in docs/physics.md).
    [("strain_feedback", 0.35, 0.31e-3), ("passivity_pid", 0.43, 0.62e-3)],
)
def test_an_unstable_loop_reports_where_it_would_be_stable(
    truth: FlexLinkModel, design: FlexLinkModel, name: str, k_max: float, d_max: float
) -> None:
    """The paper's loops at 1 ms are unstable; instead of zeros the margins give the gain
    factors and delays for which they would be stable, and the independent lifted model
    agrees both ways: stable 2 % inside each edge, unstable 2 % outside, and unstable at the
    operating point itself."""
    ctrl = make_controller(name, model=design, estimate="filtered")
    m = margins(truth, ctrl, 1000.0, 1e-3)
    form = ctrl.linear_form()
    assert not m.stable and lifted_rho(truth, form, 1e-3) > 1.0
    ((k_lo, k_hi),) = m.stable_gain_ranges
    assert k_lo == 0.0 and k_hi == pytest.approx(k_max, abs=0.01)
    assert (m.gain_margin_low, m.gain_margin) == (k_lo, k_hi)
    assert lifted_rho(truth, form, 1e-3, 0.98 * k_hi) < 1.0
    assert lifted_rho(truth, form, 1e-3, 1.02 * k_hi) > 1.0
    ((d_lo, d_hi),) = m.stable_delay_ranges_s
    assert d_lo == 0.0 and d_hi == pytest.approx(d_max, abs=0.01e-3)
    assert m.delay_margin_s == d_hi < 1e-3  # below the rig's delay: why it is unstable
    assert lifted_rho(truth, form, 0.98 * d_hi) < 1.0
    assert lifted_rho(truth, form, 1.02 * d_hi) > 1.0
    d = m.to_dict()
    assert d["stable_gain_ranges"] == [[0.0, k_hi]] and d["gain_margin"] == k_hi


def _step_mode_from_a_rig_run(name: str, payload_kg: float) -> tuple[float, float]:
    """The ringing pair a step puts most into the tip deflection (8-40 Hz band, ζ ≤ 0.5),
    found without ``controlcore.margins``: the poles are the independent lifted model's, the
    amplitudes a least-squares fit of λᵏ to the true tip deflection of a SimRig run (the real
    controller's ``update``, 1 ms delay, sensors fine enough to be linear: 2³⁰ counts,
    32-bit gauges)."""
    truth = FlexLinkModel(FlexLinkParams.paper().replace(payload_mass=payload_kg), 5)
    design = FlexLinkModel(FlexLinkParams.paper(), 3)  # the payload is unknown to the design
    ctrl = make_controller(name, model=design, delay_s=1e-3)
    lam = lifted_eigenvalues(truth, ctrl.linear_form(), 1e-3, 1)
    lam = lam[(np.abs(lam) > 1e-3) & (lam.imag >= -1e-12)]
    rig = SimRigConfig().updated(
        {"delay_s": 1e-3, "payload_mass": payload_kg, "encoder_counts_per_rev": 2**30,
         "adc_bits": 32}
    ).build(1000.0, "virtual")  # fmt: skip
    rig.configure()
    rig.activate()
    est, ref = Estimator(design, DT), Step(0.2)
    c_tip = rig.model.output_matrix("tip_deflection")[0]
    y = []
    for _ in range(1500):
        r = rig.read()
        y.append(c_tip @ rig.true_state)
        rig.write(ctrl.update(est.update(r), ref.evaluate(r.t)))
        rig.advance(DT)
    k0 = 10  # the input is constant from here on: the response is a sum of modes
    k = np.arange(len(y) - k0)
    cols, pairs = [np.ones(k.size)], []
    for z in lam:
        p = z**k
        if z.imag > 1e-12:
            pairs.append((z, len(cols)))
            cols += [p.real, p.imag]
        else:
            cols.append(p.real)
    basis = np.column_stack(cols)
    coef, *_ = np.linalg.lstsq(basis, np.asarray(y[k0:]) / 0.2, rcond=1e-12)
    assert np.max(np.abs(basis @ coef - np.asarray(y[k0:]) / 0.2)) < 1e-5  # the fit is exact
    best = (0.0, math.nan, math.nan)
    for z, j in pairs:
        s = np.log(z) / DT
        w, zeta = abs(s), -s.real / abs(s)
        amp = abs(complex(coef[j], coef[j + 1]))
        if 2 * math.pi * 8 <= w <= 2 * math.pi * 40 and zeta <= 0.5 and amp > best[0]:
            best = (amp, w, zeta)
    return best[1], best[2]


@pytest.mark.parametrize("name", ["joint_pd", "strain_feedback", "passivity_pid", "lqr"])
@pytest.mark.parametrize("payload_kg", [0.0, 0.05])
def test_the_first_flexible_mode_is_the_one_the_reference_excites(
    name: str, payload_kg: float
) -> None:
    """Issue 24: not the least-damped pole (~500 rad/s at ζ ≈ 0.0005 with a payload, 563.9
    rad/s for joint PD without) but the pair a step excites in the tip: within 5 % of the one
    found independently from a rig run. Nominal joint PD: docs/physics.md's 96.4 rad/s
    (at 0 ms; 94.6 at 1 ms)."""
    truth = FlexLinkModel(FlexLinkParams.paper().replace(payload_mass=payload_kg), 5)
    ctrl = make_controller(name, model=FlexLinkModel(n_modes=3), delay_s=1e-3)
    w, zeta = closed_loop_mode(truth, ctrl, 1000.0, 1e-3)
    w_true, zeta_true = _step_mode_from_a_rig_run(name, payload_kg)
    assert w == pytest.approx(w_true, rel=0.05)
    assert 0.0 < zeta <= 0.5 and zeta == pytest.approx(zeta_true, abs=0.02)
    assert w < 2 * math.pi * 40  # in the band, never the 90 Hz mode 4
    if name == "joint_pd" and payload_kg == 0.0:
        assert w == pytest.approx(96.4, rel=0.05)
    if name == "joint_pd" and payload_kg > 0:
        assert 72.0 <= w <= 81.0  # the issue's independent review: 72-81 rad/s


def test_the_g_bound_is_the_sampled_loops_not_the_continuous_proofs(
    truth: FlexLinkModel, design: FlexLinkModel
) -> None:
    """PHYSICS.md §9: with the 3-gauge estimate at 1 kHz, g = -0.9 grows (mode 5,
    |λ| ≈ 1.0008) and g = 2 is stable, so g > -1 is not the stable range. The gain model's
    bounds must lie inside the range stable on the sampled loop for both estimates."""

    def rho(g: float, estimate: str, delay_s: float = 0.0) -> float:
        ctrl = make_controller(
            "strain_feedback", model=design, delay_s=delay_s, g=g, estimate=estimate
        )
        return float(
            np.max(np.abs(closed_loop(truth, ctrl.linear_form(), DT, delay_s).eigenvalues()))
        )

    def filtered_law(g: float) -> LinearForm:
        """τ = kp(θ_d − θ) − kv θ̇ + g M̂₀ on the loop's Estimator, assembled here."""
        est = Estimator(design, DT)
        outs = est.linear_outputs()
        row = np.zeros(len(outs) + 1)
        row[outs.index("hub_angle")], row[outs.index("hub_rate")] = -3.0, -1.2
        row[outs.index("root_moment")], row[-1] = g, 3.0
        law = static_form(row, (*outs, "reference"), ("torque",))
        return series(est.linear_form(), law, passthrough=1)

    def rho_of(form: LinearForm) -> float:
        return float(np.max(np.abs(closed_loop(truth, form, DT, 0.0).eigenvalues())))

    ours = make_controller("strain_feedback", model=design, estimate="filtered")
    assert rho_of(filtered_law(1.0)) == pytest.approx(rho_of(ours.linear_form()), abs=1e-12)
    assert rho_of(filtered_law(-0.9)) == pytest.approx(1.0008, abs=2e-4)  # grows
    assert rho_of(filtered_law(2.0)) < 1.0 and rho(2.0, "filtered") < 1.0
    with pytest.raises(ValueError, match="g"):
        make_controller("strain_feedback", g=-0.9)  # refused: the sampled loop grows
    for estimate, delays in (("filtered", (0.0,)), ("observer", (0.0, 0.001, 0.002))):
        for d in delays:
            assert rho(G_MIN, estimate, d) < 1.0 and rho(G_MAX, estimate, d) < 1.0, (estimate, d)
    help_text = StrainFeedbackGains.model_fields["g"].description
    assert "sampled" in help_text and "does not hold" in help_text


def _first_mode_residual(truth, design, kind: str, t_check: float) -> float:
    """Amplitude of the closed loop's first flexible mode after a 1.57 rad step (shaped by
    ``kind``), measured on a SimRig run: the true plant state and the controller's observer
    state at ``t_check`` projected on that mode's left eigenvector."""
    ctrl = make_controller("strain_feedback", model=design)
    loop = closed_loop(truth, ctrl.linear_form(), DT, 0.0)
    lam, V = np.linalg.eig(loop.A)
    w, z = closed_loop_mode(truth, ctrl, 1000.0, 0.0)
    target = np.exp(complex(-z * w, w * math.sqrt(1 - z * z)) * DT)
    i = int(np.argmin(np.abs(lam - target)))
    left = np.linalg.inv(V)[i]
    x_eq = np.linalg.solve(np.eye(lam.size) - loop.A, loop.B * 1.57)
    base = Step(1.57)
    ref = base if kind == "none" else Shaped(base, design_shaper(kind, w, z))
    rig = SimRigConfig().updated({"delay_s": 0.0}).build(1000.0, "virtual")
    assert rig.model.n_modes == 5
    rig.configure()
    rig.activate()
    est = Estimator(design, DT)
    obs = ctrl._observer
    peak = 0.0
    for _ in range(int(round(t_check / DT))):
        r = rig.read()
        tau = ctrl.update(est.update(r), ref.evaluate(r.t))
        rig.write(tau)
        rig.advance(DT)
        peak = max(peak, abs(tau))
    assert peak < rig.params.torque_limit  # no saturation: the linear picture holds
    x = np.concatenate([rig.true_state, obs.state.xbar, obs.state.line])
    return float(abs(left @ (x - x_eq)))


def test_shapers_on_the_closed_loop_mode_remove_its_residual_vibration(
    truth: FlexLinkModel, design: FlexLinkModel
) -> None:
    """Issue 12 item 7: the default strain feedback's first flexible mode (measured 99.7 rad/s,
    ζ = 0.168, from the closed loop's eigenvalues) is the one to shape on; ZV and ZVD designed
    there leave at most 20 % / 10 % of the unshaped amplitude of that one mode. (This is the
    mode's own amplitude, not the residual vibration a control engineer measures: that is
    tests/controlcore/test_shaping.py, and much less flattering.) Measured on the sim
    rig: 2.8 % and 1.6 % (0.2 % and ≈ 0 % on the linear loop; the rest is encoder
    quantisation). All three are read at the same instant, just after the ZVD's last impulse,
    so the decay between is the same."""
    for d in (0.0, 0.001, 0.002):
        ctrl = make_controller("strain_feedback", model=design, delay_s=d)
        w, z = closed_loop_mode(truth, ctrl, 1e3, d)
        assert w == pytest.approx(99.68, rel=0.01) and z == pytest.approx(0.168, abs=0.005)
    w, z = closed_loop_mode(truth, make_controller("strain_feedback", model=design), 1e3, 0.0)
    t_check = design_shaper("zvd", w, z).times[-1] + 0.005
    plain = _first_mode_residual(truth, design, "none", t_check)
    assert plain > 1e-3  # the unshaped step really excites the mode
    assert _first_mode_residual(truth, design, "zv", t_check) <= 0.2 * plain
    assert _first_mode_residual(truth, design, "zvd", t_check) <= 0.1 * plain
