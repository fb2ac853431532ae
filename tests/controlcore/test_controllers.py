"""The controllers: contract, the paper's claims in SI, and the issue's acceptance tests.

Closed-loop runs use a 5-mode plant as the truth and the 3-mode model for every design, with
the encoder quantised (4096 counts/rev), so spill-over and sensor effects are honest. Step
metrics are on the true tip angle θ + w(L)/L.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from pydantic import ValidationError

from controlcore.analysis import StepMetrics, TrackingMetrics, step_metrics, tracking_metrics
from controlcore.controllers import (
    Controller,
    controller_classes,
    gain_schemas,
    make_controller,
    mir_rate_residues,
)
from controlcore.controllers.lqr import lqr_closed_loop
from controlcore.model import FlexLinkModel
from controlcore.references import Reference, Sine, Step
from controlcore.signals import Measurement, RefSample
from controlcore.simulate import SimResult, simulate

STEP = 1.57  # [rad] the paper's step
NAMES = ("open_loop", "joint_pd", "strain_feedback", "passivity_pid", "lqr")


@pytest.fixture(scope="module")
def truth() -> FlexLinkModel:
    return FlexLinkModel(n_modes=5)


@pytest.fixture(scope="module")
def design() -> FlexLinkModel:
    return FlexLinkModel(n_modes=3)


def run_step(
    truth: FlexLinkModel, design: FlexLinkModel, name: str, duration: float = 3.5, **gains: Any
) -> tuple[StepMetrics, SimResult]:
    ctrl = make_controller(name, model=design, **gains)
    res = simulate(truth, ctrl, Step(STEP), duration)
    m = step_metrics(
        res.t, res.tip_angle, STEP, torque=res.torque, tip_deflection=res.tip_deflection
    )
    return m, res


# --- contract ------------------------------------------------------------------------------
def test_every_controller_is_registered_with_a_described_gain_model() -> None:
    assert set(controller_classes()) == set(NAMES)
    schemas = gain_schemas()
    for name in NAMES:
        entry = schemas[name]
        assert entry["description"]
        props = entry["schema"]["properties"]
        # Every gain carries a description with its unit or meaning for the web form.
        assert all(p.get("description") for p in props.values()), name
        assert set(entry["defaults"]) == set(props)
    assert {"kp", "kd"} <= set(schemas["joint_pd"]["schema"]["properties"])
    assert {"kp", "kv", "g", "variant"} <= set(schemas["strain_feedback"]["schema"]["properties"])
    pid = set(schemas["passivity_pid"]["schema"]["properties"])
    assert {"kp", "ki", "kd", "Kx", "wf", "modal_weights", "alpha", "beta"} <= pid


@pytest.mark.parametrize("name", NAMES)
def test_contract_update_is_finite_and_reset_restores_the_first_output(
    name: str, design: FlexLinkModel
) -> None:
    ctrl = make_controller(name, model=design)
    assert isinstance(ctrl, Controller)
    m = Measurement(hub_angle=0.1, hub_rate=0.2, strains=np.array([1e-4, -5e-5, 2e-5]))
    m.modal[:] = [0.01, -0.002, 0.0005]
    m.root_moment = 0.05
    ref = RefSample(0.5, 0.1, 0.0)
    first = ctrl.update(m, ref)
    outs = [first] + [ctrl.update(m, ref) for _ in range(50)]
    assert all(isinstance(u, float) and math.isfinite(u) for u in outs)
    ctrl.reset()
    # After reset the controller forgets its states: the same input gives the same output.
    assert ctrl.update(m, ref) == pytest.approx(first, rel=1e-12, abs=1e-15)


@pytest.mark.parametrize(
    ("name", "gains"),
    [
        ("strain_feedback", {"g": -1.0}),  # the stability bound g > -1
        ("strain_feedback", {"g": -3.0}),
        ("joint_pd", {"kp": math.nan}),
        ("joint_pd", {"kp": -1.0}),
        ("joint_pd", {"kq": 1.0}),  # unknown gain
        ("passivity_pid", {"modal_weights": (1.0, 1.0)}),  # 3 gauges → 3 weights
        ("passivity_pid", {"modal_weights": (1.0, -1.0, 1.0)}),  # k_i > 0 for passivity
        ("passivity_pid", {"wf": 4000.0}),  # above the Nyquist rate π/dt at 1 kHz
        ("open_loop", {"profile": "chirp", "f1_hz": 600.0}),  # above half the loop rate
        ("lqr", {"r": 0.0}),
    ],
)
def test_bad_gains_are_refused(name: str, gains: dict) -> None:
    with pytest.raises((ValidationError, ValueError)):
        make_controller(name, **gains)


def test_unknown_controller_names_the_choices() -> None:
    with pytest.raises(KeyError, match="joint_pd"):
        make_controller("bang_bang")


def test_live_gain_change_keeps_the_internal_states(design: FlexLinkModel) -> None:
    ctrl = make_controller("passivity_pid", model=design)
    m = Measurement(hub_angle=0.2)
    for _ in range(100):
        ctrl.update(m, RefSample(1.0))
    integral = ctrl._integral  # type: ignore[attr-defined]
    assert integral > 0  # the error has been integrated
    ctrl.set_gains(kp=2.0)
    assert ctrl.gains.kp == 2.0  # type: ignore[attr-defined]
    assert ctrl._integral == integral  # type: ignore[attr-defined]
    with pytest.raises(ValidationError):
        ctrl.set_gains(kp=-1.0)
    assert ctrl.gains.kp == 2.0  # type: ignore[attr-defined] - a refused change changes nothing


# --- open loop -----------------------------------------------------------------------------
def test_open_loop_profiles_start_at_the_first_update(design: FlexLinkModel) -> None:
    def torques(ctrl: Controller, t0: float, n: int) -> np.ndarray:
        m = Measurement()
        out = []
        for k in range(n):
            m.t = t0 + k * 1e-3
            out.append(ctrl.update(m, RefSample()))
        return np.array(out)

    pulse = make_controller("open_loop", model=design, profile="pulse", amplitude=0.5)
    u = torques(pulse, 7.0, 100)  # the profile's clock starts at t = 7 s
    assert np.count_nonzero(u == 0.5) == 50 and np.all(u[50:] == 0.0)  # 50 ms pulse
    const = make_controller(
        "open_loop", model=design, profile="constant", amplitude=-0.2, start_s=0.01
    )
    u = torques(const, 0.0, 20)
    assert np.all(u[:10] == 0.0) and np.all(u[10:] == -0.2)
    ms = make_controller("open_loop", model=design, profile="multisine", amplitude=0.3)
    u = torques(ms, 0.0, 20_000)
    # Scaled so that its peak is the amplitude (found on a dense grid: within 0.5 %).
    assert np.max(np.abs(u)) == pytest.approx(0.3, rel=5e-3)
    chirp = make_controller(
        "open_loop", model=design, profile="chirp", amplitude=0.1, duration_s=2.0
    )
    u = torques(chirp, 0.0, 3000)
    assert np.max(np.abs(u)) <= 0.1 and np.all(u[2000:] == 0.0)


# --- strain feedback -------------------------------------------------------------------------
def test_strain_feedback_reaches_1_57_rad_within_1_3_s_without_overshoot(
    truth: FlexLinkModel, design: FlexLinkModel
) -> None:
    """The issue's test: kp 3, kv 1.2, g 1 from the gauge signals (M̂₀ from the 3-gauge
    estimate). Measured: settles (2 %) in 1.035 s, overshoot 0.07 %, 108 mm peak deflection."""
    m, _ = run_step(truth, design, "strain_feedback", kp=3.0, kv=1.2, g=1.0)
    assert m.settling_time <= 1.3
    assert m.overshoot <= 2.0
    # Zero steady-state error up to one encoder count (1.5 mrad) of quantisation.
    assert abs(m.steady_state_error) < 2e-3


def _strain_loop_max_real(model: FlexLinkModel, g: float, moment_row: np.ndarray) -> float:
    """Largest real part of the continuous closed loop τ = −kp θ − kv θ̇ + g·(row·q)."""
    n = model.n_modes
    K = np.zeros(model.n_states)
    K[0], K[n + 1] = -3.0, -1.2
    K[1 : n + 1] = g * moment_row
    return float(np.max(np.linalg.eigvals(model.A + model.B @ K[None, :]).real))


@pytest.mark.parametrize("n_modes", [3, 5, 10])
def test_strain_feedback_linearisation_is_stable_exactly_for_g_above_minus_one(
    n_modes: int,
) -> None:
    model = FlexLinkModel(n_modes=n_modes)
    row = model.root_moment_row()  # M₀ = EI·w''(0) = row·q
    for g in (-0.95, -0.5, 0.0, 1.0, 5.0, 20.0, 100.0):
        assert _strain_loop_max_real(model, g, row) < 0, g
    for g in (-1.05, -1.5, -3.0):
        assert _strain_loop_max_real(model, g, row) > 0, g


def test_strain_feedback_with_the_estimated_moment_has_a_smaller_stable_range(
    truth: FlexLinkModel, design: FlexLinkModel
) -> None:
    """Spill-over, stated so that it stays visible: the gauges sit at the zeros of φ₄'' and so
    hide mode 4, but mode 5 leaks into the 3-mode estimate M̂₀. On the 5-mode truth the loop
    with M̂₀ is stable at the default g = 1 and unstable at g = 2 (threshold ≈ 1.65); the exact
    root moment is stable at g = 2 and far beyond."""
    from controlcore.estimation import Estimator

    est = Estimator(design)
    leaky = est.moment_row @ est.decoupler.estimator_matrix @ truth.strain_matrix()
    assert _strain_loop_max_real(truth, 1.0, leaky) < 0
    assert _strain_loop_max_real(truth, 2.0, leaky) > 0
    assert _strain_loop_max_real(truth, 2.0, truth.root_moment_row()) < 0


def test_the_paper_integral_variant_adds_no_damping_near_the_set_point(
    truth: FlexLinkModel, design: FlexLinkModel
) -> None:
    """(27) read with (28)–(30): σ·z is second order, so for a small move the loop is plain PD
    (g = 0). The responses to a 0.02 rad step coincide within 1 % of the peak deflection,
    whereas the linear law with g = 1 reduces that peak by more than 10 %."""
    ref = Step(0.02)

    def tip(**gains: Any) -> np.ndarray:
        ctrl = make_controller("strain_feedback", model=design, **gains)
        return simulate(truth, ctrl, ref, 1.5).tip_deflection

    integral = tip(variant="paper_integral", kf=1.0)
    pd = tip(g=0.0)
    linear = tip(g=1.0)
    peak = np.max(np.abs(pd))
    assert np.max(np.abs(integral - pd)) < 0.01 * peak
    assert np.max(np.abs(linear)) < 0.9 * peak


# --- passivity-based PID ----------------------------------------------------------------------
@pytest.mark.parametrize(
    "weights", [(1.0, 1.0, 1.0), (3.0, 3.0, 3.0), (0.1, 0.5, 2.0), (10.0, 0.2, 4.0)]
)
@pytest.mark.parametrize("n_modes", [3, 5])
def test_tau_to_mir_rate_has_positive_residues_for_positive_weights(
    weights: tuple[float, ...], n_modes: int
) -> None:
    model = FlexLinkModel(n_modes=n_modes)
    k = np.ones(n_modes)
    k[:3] = weights
    poles, residues = mir_rate_residues(model, k)
    moving = np.abs(poles) > 1e-9  # the θ integrator is unobservable from d/dt y (residue 0)
    assert np.all(residues[moving].real > 0)
    # With ζ ≈ 0.001–0.014 each residue is nearly real (c/2 of c·s/(s² + ω²)): |Im| < 5 % Re.
    assert np.all(np.abs(residues[moving].imag) < 0.05 * residues[moving].real)


def test_the_true_tip_and_the_reduced_models_reflected_output_are_not_passive() -> None:
    coupled = FlexLinkModel(n_modes=3)
    # The physical tip, y = Lθ + Σ φᵢ(L) qᵢ (weights −φᵢ(L)): odd system modes go negative.
    _, res = mir_rate_residues(coupled, (-1.0, 1.0, -1.0))
    assert res[2].real < 0  # the first system mode (index 0: θ, 1: rigid, 2: first pair)
    # The paper's (22), y = Lθ − Σ φᵢ(L) qᵢ, on its reduced model (17)–(18): the even mode has
    # the negative coefficient (PHYSICS.md §5; the paper's sentence has it backwards).
    reduced = FlexLinkModel(n_modes=3, variant="paper_reduced")
    _, res = mir_rate_residues(reduced, (1.0, -1.0, 1.0))
    assert res[2].real > 0 and res[3].real < 0 and res[4].real > 0


def _joint_pd_best_deflection(
    truth: FlexLinkModel, design: FlexLinkModel, settle_by: float
) -> float:
    """Smallest peak tip deflection of any joint PD on a (kp, kd) grid that settles by then."""
    best = math.inf
    for kp in (1.5, 2.0, 2.5, 3.0, 4.0):
        for kd in np.arange(0.4, 1.35, 0.1):
            m, _ = run_step(truth, design, "joint_pd", duration=2.5, kp=kp, kd=float(kd))
            if m.settling_time <= settle_by:
                best = min(best, m.peak_tip_deflection)
    return best


def test_passivity_pid_settles_in_time_and_bends_the_beam_less_than_joint_pd(
    truth: FlexLinkModel, design: FlexLinkModel
) -> None:
    """PHYSICS.md §5 SI gains (the defaults: kp 1.5, Kx 0.6, ki 0.06, kᵢ = 1, ωf 400).
    Measured: 2 % settling 0.80 s, overshoot 1.4 %, 92 mm peak deflection. A joint PD tuned
    to settle as fast (best of a 5×10 gain grid, 10 % slack on the time) bends the beam
    ≈ 155 mm or more."""
    m, _ = run_step(truth, design, "passivity_pid", duration=3.5)
    assert m.settling_time <= 2.5
    assert 0.06 < m.peak_tip_deflection < 0.12  # the "~90 mm" of PHYSICS.md §5
    rival = _joint_pd_best_deflection(truth, design, 1.1 * m.settling_time)
    assert math.isfinite(rival)  # some joint PD does settle that fast: the comparison is real
    assert m.peak_tip_deflection < rival


def test_passivity_pid_anti_windup_stops_a_saturating_kick_from_winding_the_integrator(
    truth: FlexLinkModel, design: FlexLinkModel
) -> None:
    """β = 0.1 s makes the feed-forward kick J_t·1.57/β² ≈ 12 N·m: saturated for many cycles.
    Plain back-calculation would drive the integrator far negative and leave a 0.2 rad error
    for tens of seconds; unwinding only towards zero keeps the settling time under 2 s."""
    for scheme in ("back_calculation", "clamp"):
        m, res = run_step(
            truth, design, "passivity_pid", duration=3.5, beta=0.1, anti_windup=scheme
        )
        assert np.max(np.abs(res.torque)) == pytest.approx(5.0)  # it did saturate
        assert m.settling_time < 2.0, scheme


def test_passivity_pid_tracks_the_papers_sine_with_a_small_lag(
    truth: FlexLinkModel, design: FlexLinkModel
) -> None:
    """Fig. 10's y_d = 0.2617 sin(2t), weights 3, analytic-acceleration feed-forward: measured
    max error 0.021 rad, lag 0.9°. Without the rate and acceleration feed-forward the loop
    lags ≈ 40°."""
    ref: Reference = Sine(0.2617, 1.0 / math.pi)

    def track(**gains: Any) -> TrackingMetrics:
        ctrl = make_controller(
            "passivity_pid", model=design, modal_weights=(3.0, 3.0, 3.0), **gains
        )
        res = simulate(truth, ctrl, ref, 12.0)
        return tracking_metrics(
            res.t, res.reference, res.tip_angle, frequency_hz=1.0 / math.pi, t_from=6.0
        )

    good = track(feedforward="reference_accel", beta=0.0)
    assert good.max_error < 0.03
    assert abs(good.phase_lag) < math.radians(5.0)
    plain = track(alpha=0.0, rate_feedforward=False)
    assert plain.phase_lag > math.radians(30.0)


# --- LQR + Kalman ------------------------------------------------------------------------------
def test_lqr_with_kalman_filter_is_stable_on_bigger_plants(design: FlexLinkModel) -> None:
    ctrl = make_controller("lqr", model=design)
    # Discrete closed loop (plant, filter, regulator): all |λ| < 1, on the design model and on
    # 5- and 10-mode truths whose extra modes reach the filter through the gauges.
    for truth_modes in (3, 5, 10):
        truth = FlexLinkModel(n_modes=truth_modes)
        assert np.max(np.abs(lqr_closed_loop(ctrl, truth))) < 1.0, truth_modes
    with_integral = make_controller("lqr", model=design, q_integral=20.0)
    assert np.max(np.abs(lqr_closed_loop(with_integral, FlexLinkModel(n_modes=5)))) < 1.0


def test_lqr_settles_faster_than_joint_pd_with_less_deflection(
    truth: FlexLinkModel, design: FlexLinkModel
) -> None:
    """Measured: LQR 0.95 s / 100 mm / overshoot 0.9 %; joint PD (defaults kp 1.5, kd 0.6,
    its best-settling kd for that kp) 1.04 s / 112 mm."""
    lqr, _ = run_step(truth, design, "lqr")
    pd, _ = run_step(truth, design, "joint_pd")
    assert lqr.settled and pd.settled
    assert lqr.settling_time < pd.settling_time
    assert lqr.peak_tip_deflection < pd.peak_tip_deflection
    assert abs(lqr.steady_state_error) < 2e-3  # reference feed-forward: no offset


def test_lqr_integral_action_removes_the_offset_of_a_torque_bias(
    truth: FlexLinkModel, design: FlexLinkModel
) -> None:
    """A 0.1 N·m bias the filter does not know: without the integrator the angle stays off by
    bias/K_θ ≈ 0.1 rad; with q_integral = 20 the error is gone (< 2 mrad) after 6 s."""
    ref = Step(STEP)

    def final_error(**gains: Any) -> float:
        ctrl = make_controller("lqr", model=design, **gains)

        def biased(t: float, m: Measurement) -> float:
            return ctrl.update(m, ref(t)) + 0.1

        res = simulate(truth, biased, ref, 6.0)
        return STEP - float(np.mean(res.tip_angle[-500:]))

    assert abs(final_error()) > 0.05
    assert abs(final_error(q_integral=20.0)) < 2e-3


# --- bumpless transfer -------------------------------------------------------------------------
@pytest.fixture(scope="module")
def fine_models() -> tuple[FlexLinkModel, FlexLinkModel]:
    """Truth and design with a 2²⁴ counts/rev encoder: per-cycle torque changes are then the
    laws' own, not the 0.2–0.5 N·m chatter that 4096-count steps make through kd or kv."""
    from controlcore.params import FlexLinkParams

    fine = FlexLinkParams.paper().replace(encoder_counts_per_rev=2**24)
    return FlexLinkModel(fine, 5), FlexLinkModel(fine, 3)


def _switch_run(
    models: tuple[FlexLinkModel, FlexLinkModel],
    target: str,
    *,
    bumpless: bool,
    t_switch: float = 0.3,
) -> tuple[SimResult, int]:
    """Joint PD drives a 1.57 rad step; at t_switch (mid-move) control passes to ``target``."""
    truth, design = models
    ref = Step(STEP)
    first = make_controller("joint_pd", model=design)
    second = make_controller(target, model=design)
    k_switch = int(round(t_switch / 1e-3))
    state = {"k": 0, "last": 0.0, "active": first}

    def control(t: float, m: Measurement) -> float:
        if state["k"] == k_switch:
            if bumpless:
                second.bumpless_from(m, ref(t), state["last"])
            state["active"] = second
        u = state["active"].update(m, ref(t))
        u = max(-5.0, min(5.0, u))  # what the supervisor would apply
        state["k"] += 1
        state["last"] = u
        return u

    return simulate(truth, control, ref, 2.5), k_switch


@pytest.mark.parametrize("target", ["passivity_pid", "strain_feedback", "lqr", "joint_pd"])
def test_a_controller_switch_mid_move_is_bumpless(
    target: str, fine_models: tuple[FlexLinkModel, FlexLinkModel]
) -> None:
    res, k = _switch_run(fine_models, target, bumpless=True)
    d = np.abs(np.diff(res.torque))
    # Per-cycle torque changes of the running move: ≈ 0.015 N·m under the joint PD before the
    # switch, ≈ 0.02–0.03 N·m under the new law once it runs (it reacts to the ringing beam).
    # A bump is a change beyond both (a cold switch jumps by 2–2.7 N·m, see below).
    limit = max(0.05, 2.0 * np.max(d[k - 50 : k - 1]), 1.5 * np.max(d[k + 50 : k + 150]))
    assert d[k - 1] <= limit  # the switching cycle itself (measured: 0 N·m)
    # Nor in the next 30 cycles (filters restarted at rest would kick once they catch up).
    assert np.max(d[k : k + 30]) <= limit
    # And the run still ends at the set-point: the transfer offset decays away.
    assert abs(np.mean(res.tip_angle[-200:]) - STEP) < 0.03


def test_without_bumpless_preparation_the_switch_would_jump(
    fine_models: tuple[FlexLinkModel, FlexLinkModel],
) -> None:
    """The bumpless test above can fail: switching cold to the passivity PID mid-move (its
    compensator and feed-forward starting from rest) jumps the torque by well over 0.1 N·m."""
    res, k = _switch_run(fine_models, "passivity_pid", bumpless=False)
    assert abs(res.torque[k] - res.torque[k - 1]) > 0.1


# --- the rig's delay, quantisation and noise (issue 12) -------------------------------------
def rig_step(name: str, delay_s: float, duration: float = 4.0, **gains: Any) -> dict[str, float]:
    """A 1.57 rad step on the sim rig through the loop (``run_experiment``): 5-mode plant,
    4096-count encoder, 5 mV rms gauge noise, transport delay ``delay_s``; metrics of the true
    tip angle, torque rms and saturated samples after 3 s."""
    from controlcore.experiment import run_experiment

    spec = {
        "controller": {"name": name, "gains": gains},
        "reference": {"kind": "step", "amplitude": STEP},
        "duration_s": duration,
        "rig": {"actuator": {"delay_s": delay_s}, "gauge_noise_v": 0.005},
    }
    r = run_experiment(spec)
    m = step_metrics(
        r.t,
        r["true_tip_angle"],
        STEP,
        initial=0.0,
        torque=r["torque"],
        tip_deflection=r["true_tip_deflection"],
    )
    late = r["torque"][r.t >= 3.0]
    late = late if late.size else np.zeros(1)  # a faulted run may end before 3 s
    limit = 5.0
    return {
        "settling": m.settling_time,
        "peak_tip": m.peak_tip_deflection,
        "overshoot": m.overshoot,
        "rms_after_3s": float(np.sqrt(np.mean(late**2))),
        "saturated_after_3s": int(np.count_nonzero(np.abs(late) >= limit - 1e-9)),
        "mode": r.meta["mode"],
    }


# Measured (delay 0 / 1 / 2 ms): strain feedback settles in 1.016 / 1.017 / 1.018 s with
# 110.8 mm peak tip deflection, torque rms after 3 s 0.016 N·m; passivity PID 0.798 / 0.800 /
# 0.801 s, 92.5 mm, 0.010 N·m. ±5 % on settling and peak deflection catches a regression;
# the targets (1.5 s / 2.0 s, 0.1 N·m, no saturation) are asserted as well.
ROBUST = {
    "strain_feedback": {"settling": 1.017, "peak_tip": 0.1108, "target": 1.5},
    "passivity_pid": {"settling": 0.800, "peak_tip": 0.0925, "target": 2.0},
}


@pytest.mark.parametrize("name", sorted(ROBUST))
@pytest.mark.parametrize("delay_s", [0.0, 0.001, 0.002])
def test_the_default_gains_survive_the_rigs_delay_quantisation_and_noise(
    name: str, delay_s: float
) -> None:
    expected = ROBUST[name]
    m = rig_step(name, delay_s)
    assert m["mode"] == "IDLE"  # the run completed, no fault
    assert m["settling"] <= expected["target"]
    assert m["settling"] == pytest.approx(expected["settling"], rel=0.05)
    assert m["peak_tip"] == pytest.approx(expected["peak_tip"], rel=0.05)
    assert m["rms_after_3s"] <= 0.1
    assert m["saturated_after_3s"] == 0


def test_the_papers_delay_free_gains_limit_cycle_at_1_ms() -> None:
    """The preset "paper" is the issue's turn-1 loop: at 1 ms of delay it shakes the beam at
    the torque limit (measured 4.2 N·m rms, 54 % of samples saturated after 3 s) — unless the
    supervisor stops it, which is a fault, not a completed run."""
    from controlcore.controllers import preset_gains

    m = rig_step("strain_feedback", 0.001, **preset_gains("strain_feedback", "paper"))
    assert m["mode"] == "FAULT" or (m["rms_after_3s"] > 1.0 and m["saturated_after_3s"] > 100)
    schemas = gain_schemas()
    assert schemas["strain_feedback"]["presets"]["paper"]["estimate"] == "filtered"
    assert schemas["passivity_pid"]["presets"]["paper"]["wf"] == 400.0


# --- measured time ---------------------------------------------------------------------------
def _jittered_times(n: int, seed: int = 3) -> np.ndarray:
    """Reading times with ±40 % jitter around 1 ms and two stalls (12 and 30 periods)."""
    rng = np.random.default_rng(seed)
    h = 1e-3 * (1.0 + rng.uniform(-0.4, 0.4, n))
    h[n // 3] = 12e-3
    h[2 * n // 3] = 30e-3
    h[n // 2] = 1e-3  # and one nominal interval
    return np.concatenate([[0.0], np.cumsum(h[:-1])])


def test_the_observer_tracks_a_free_beam_read_at_irregular_instants(design: FlexLinkModel) -> None:
    """The design model ringing freely (τ = 0), read at jittered instants with stalls: the
    filter propagates over each measured interval, so its estimate stays on the true state
    (rate error below 2 % of the peak rate). Predicting one nominal period per reading instead
    (the old assumption) is off by the stall's whole motion."""
    from controlcore.plant import discretize

    ctrl = make_controller("strain_feedback", model=design)  # the observer lqr and pid share
    obs = ctrl._observer  # type: ignore[attr-defined]
    times = _jittered_times(200)
    s0 = np.zeros(design.n_states)
    s0[design.n_modes + 1] = 2.0  # hub spinning at 2 rad/s
    s0[1] = 0.01  # and the beam bent
    C = np.vstack([design.output_matrix("hub_angle"), design.output_matrix("strain")])
    m = Measurement(strains=np.zeros(3), modal=np.zeros(3), modal_rate=np.zeros(3))
    s, t_prev, worst, peak = s0.copy(), 0.0, 0.0, 0.0
    for k, t in enumerate(times):
        Phi, _ = discretize(design.A, design.B, t - t_prev) if t > t_prev else (np.eye(s.size), 0)
        s = Phi @ s
        t_prev = t
        y = C @ s
        m.t, m.hub_angle, m.strains[:] = float(t), float(y[0]), y[1:]
        if k == 0:
            obs.prime(m)
            obs.state.xbar[:] = s  # start on the truth: the test is about propagation
        x = obs.correct(m)
        obs.commit(0.0)
        if k > 20:
            worst = max(worst, abs(x[design.n_modes + 1] - s[design.n_modes + 1]))
        peak = max(peak, abs(s[design.n_modes + 1]))
    assert worst < 0.02 * peak


def test_a_stall_mid_move_is_not_read_as_a_fast_move(design: FlexLinkModel) -> None:
    """A 30 ms gap between readings while the hub turns at ≈ 2 rad/s (the rig holds the last
    torque). With the measured interval the rate estimate stays ≈ 2 rad/s, so the first torque
    after the stall is within 0.5 N·m of the one a stall-free run gives at that instant; with
    an assumed 1 ms the estimator would read 30× the rate (−kv·60 rad/s: far past the limit)."""
    from controlcore.estimation import Estimator
    from controlcore.simrig import SimRig

    def run(stall: bool, estimate: str) -> tuple[float, float]:
        """(torque, rate estimate) of the first cycle after the stall (k = 330)."""
        rig = SimRig(clock="virtual")
        rig.configure()
        rig.activate()
        est = Estimator(design)
        ctrl = make_controller("strain_feedback", model=design, estimate=estimate)
        ref = Step(STEP)
        for k in range(331):
            if stall and 300 <= k < 330:
                rig.advance(1e-3)  # no reading, no command: the rig holds the old torque
                continue
            r = rig.read()
            m = est.update(r)
            tau = ctrl.update(m, ref.evaluate(r.t))
            rig.write(max(-5.0, min(5.0, tau)))
            rig.advance(1e-3)
        return tau, m.hub_rate

    for estimate in ("observer", "filtered"):
        tau_stall, rate = run(True, estimate)
        tau_free, _ = run(False, estimate)
        assert 0.5 < rate < 5.0, estimate
        assert abs(tau_stall - tau_free) < 0.5, (estimate, tau_stall, tau_free)


def test_integrators_integrate_over_the_measured_interval(design: FlexLinkModel) -> None:
    """A constant 0.1 rad error read every 2 ms (the controller built for 1 ms): after 0.5 s the
    passivity PID's integral is ki·e·0.5 s, not ki·e·0.25 s; the LQR's z is e·0.5 s."""
    pid = make_controller("passivity_pid", model=design, estimate="filtered", ki=0.6)
    lqr = make_controller("lqr", model=design, q_integral=5.0, integral_zone=1.0)
    m = Measurement(strains=np.zeros(3), modal=np.zeros(3), modal_rate=np.zeros(3))
    m.hub_angle = 0.4
    for k in range(251):
        m.t = 2e-3 * k
        pid.update(m, RefSample(0.5))
        lqr.update(m, RefSample(0.5))
    # The first update has no previous reading and counts one nominal period.
    expected = 0.6 * 0.1 * (1e-3 + 0.5)
    assert pid._integral == pytest.approx(expected, rel=1e-9)  # type: ignore[attr-defined]
    # The LQR integrates its filtered angle, which converges onto the constant reading.
    assert lqr._z == pytest.approx(-0.1 * 0.5, rel=0.05)  # type: ignore[attr-defined]


def test_controllers_take_the_rigs_delay_and_refuse_an_impossible_one(
    design: FlexLinkModel,
) -> None:
    for name in NAMES:
        ctrl = make_controller(name, model=design, delay_s=0.0015)
        assert ctrl.delay_s == 0.0015
        cls = controller_classes()[name]
        assert cls(design, 1e-3, cls.Gains(), delay_s=0.002).delay_s == 0.002
        for bad in (-1e-3, math.nan, 0.5):
            with pytest.raises(ValueError, match="delay_s"):
                make_controller(name, model=design, delay_s=bad)
    # the delay reaches the observer: its delay line holds ⌈d/dt⌉ commands
    obs = make_controller("strain_feedback", model=design, delay_s=0.0015)._observer  # type: ignore[attr-defined]
    assert obs.n_line == 2 and obs.delay_s == 0.0015


def test_presets_are_full_gain_sets_in_the_schema() -> None:
    from controlcore.controllers import preset_gains

    schemas = gain_schemas()
    for name in ("strain_feedback", "passivity_pid"):
        presets = schemas[name]["presets"]
        assert presets["robust"] == schemas[name]["defaults"]
        assert presets["paper"]["estimate"] == "filtered"
        assert set(presets["paper"]) == set(schemas[name]["defaults"])
    assert preset_gains("strain_feedback", "paper")["kv"] == 1.2
    with pytest.raises(KeyError, match="paper"):
        preset_gains("joint_pd", "paper")


def test_a_gain_change_keeps_the_observers_running_estimate(design: FlexLinkModel) -> None:
    """prepare_gains redesigns the Kalman filter on a shadow copy; the commit must carry on
    from the estimate the loop kept updating meanwhile (same state object, same values)."""
    ctrl = make_controller("strain_feedback", model=design, delay_s=0.001)
    m = Measurement(
        strains=np.array([1e-4, -5e-5, 2e-5]), modal=np.zeros(3), modal_rate=np.zeros(3)
    )
    for k in range(50):
        m.t, m.hub_angle = k * 1e-3, 0.3 + 1e-3 * k
        ctrl.update(m, RefSample(0.5))
    commit = ctrl.prepare_gains(observer_torque_noise=0.05, kv=1.0)
    m.t, m.hub_angle = 50e-3, 0.35
    ctrl.update(m, RefSample(0.5))  # the loop runs on before the commit
    state = ctrl._observer.state  # type: ignore[attr-defined]
    before = state.xbar.copy()
    commit()
    assert ctrl._observer.state is state  # type: ignore[attr-defined]
    np.testing.assert_array_equal(ctrl._observer.state.xbar, before)  # type: ignore[attr-defined]
    assert ctrl.gains.kv == 1.0  # type: ignore[attr-defined]


def test_the_transfer_offset_decays_over_the_measured_interval() -> None:
    from controlcore.controllers import TransferOffset

    off = TransferOffset(1e-3, 0.2)
    off.arm(1.0)
    off.next(0.1)  # a reading 100 ms late: the offset decays by exp(-0.5), not exp(-0.005)
    assert off.next() == pytest.approx(math.exp(-0.5), rel=1e-12)


def test_a_pickled_gain_commit_applies_to_another_copy_and_keeps_its_estimate(
    design: FlexLinkModel,
) -> None:
    """LoopProcess designs a gain change on the parent's mirror and ships ``updates`` to the
    child: applied there, the redesigned observer continues from the child's running estimate,
    not from the idle mirror's."""
    import pickle

    child = make_controller("strain_feedback", model=design, delay_s=0.001)
    mirror = make_controller("strain_feedback", model=design, delay_s=0.001)
    m = Measurement(
        strains=np.array([1e-4, -5e-5, 2e-5]), modal=np.zeros(3), modal_rate=np.zeros(3)
    )
    for k in range(50):
        m.t, m.hub_angle = k * 1e-3, 0.3 + 1e-3 * k
        child.update(m, RefSample(0.5))
    shipped = pickle.loads(pickle.dumps(mirror.prepare_gains(kv=1.0)))
    state = child._observer.state  # type: ignore[attr-defined]
    before = state.xbar.copy()
    with pytest.raises(RuntimeError, match="apply_to"):
        shipped()
    shipped.apply_to(child)
    assert child.gains.kv == 1.0  # type: ignore[attr-defined]
    assert child._observer.state is state and state.primed  # type: ignore[attr-defined]
    np.testing.assert_array_equal(state.xbar, before)


@pytest.mark.parametrize("name", NAMES)
def test_a_copied_or_pickled_controller_runs_like_the_original(
    design: FlexLinkModel, name: str
) -> None:
    """The loop deep-copies designed prototypes and LoopProcess pickles controllers to its
    child: the copies must compute the same torques (the observer's buffers are views that a
    naive copy would split, freezing the filter)."""
    import copy
    import pickle

    original = make_controller(name, model=design, delay_s=0.0004)
    copies = [copy.deepcopy(original), pickle.loads(pickle.dumps(original))]
    m = Measurement(strains=np.zeros(3), modal=np.zeros(3), modal_rate=np.zeros(3))
    for k in range(200):
        m.t, m.hub_angle = k * 1e-3, 0.5 * math.sin(3.0 * k * 1e-3)
        m.strains[:] = [1e-4 * math.sin(0.05 * k), 0.0, -2e-5]
        m.hub_rate = 1.5 * math.cos(3.0 * k * 1e-3)
        want = original.update(m, RefSample(1.0))
        for c in copies:
            assert c.update(m, RefSample(1.0)) == want, k


@pytest.mark.parametrize("name", ["strain_feedback", "passivity_pid", "lqr"])
def test_a_jittering_clock_costs_no_matrix_exponential_on_the_real_time_path(
    design: FlexLinkModel, name: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A device clock jitters every cycle (the emulated board: ticks up to 2.6 ms late on this
    machine): every interval is non-nominal, so the per-interval steps must come from tables
    and closed forms designed beforehand, never from expm (≈ 50 µs quiet, ms under load)."""
    import scipy.linalg

    from controlcore.controllers import observer

    ctrl = make_controller(name, model=design, delay_s=0.0007)

    def forbidden(*args: Any, **kwargs: Any) -> None:
        raise AssertionError("expm on the real-time path")

    monkeypatch.setattr(scipy.linalg, "expm", forbidden)
    monkeypatch.setattr(observer, "discretize", forbidden)
    m = Measurement(strains=np.zeros(3), modal=np.zeros(3), modal_rate=np.zeros(3))
    for k, t in enumerate(_jittered_times(300)):
        m.t, m.hub_angle = float(t), 0.2 * math.sin(5.0 * t)
        assert math.isfinite(ctrl.update(m, RefSample(0.3))), k
