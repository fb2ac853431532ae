"""The coupled hub–beam model against PHYSICS.md §1, §3, and its conservation laws."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controlcore.model import FlexLinkModel
from controlcore.params import FlexLinkParams
from controlcore.plant import BatchPlant, Plant, replay_states


def test_table_one_derived_quantities(paper_params: FlexLinkParams) -> None:
    p = paper_params
    assert p.area == pytest.approx(8.0645e-5, rel=1e-4)
    assert p.second_moment == pytest.approx(6.7746e-11, rel=1e-4)
    assert p.flexural_rigidity == pytest.approx(4.606728, rel=1e-5)
    assert p.linear_density == pytest.approx(0.2177415, rel=1e-6)
    assert p.total_inertia == pytest.approx(0.0752864, rel=1e-6)


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("beam_length", -1.0, "beam_length must be > 0"),
        ("beam_thickness", 0.0, "beam_thickness must be > 0"),
        ("youngs_modulus", math.nan, "youngs_modulus must be finite"),
        ("hub_inertia", math.inf, "hub_inertia must be finite"),
        ("hub_friction", -0.1, "hub_friction must be >= 0"),
        ("payload_mass", "heavy", "payload_mass must be a real number"),
        ("gauge_positions", (0.1, 1.5), "gauge_positions must lie on the beam"),
        ("damping_ratios", (0.001, 1.2), "damping_ratios"),
        ("encoder_counts_per_rev", 2, "encoder_counts_per_rev"),
    ],
)
def test_bad_parameters_name_the_field(field: str, value: object, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        FlexLinkParams(**{field: value})


def test_coupling_coefficients_have_the_physical_sign(model3: FlexLinkModel) -> None:
    np.testing.assert_allclose(model3.coupling, [-1.137651, -0.181534, -0.064833], rtol=1e-5)


def test_system_frequencies_with_three_modes(model3: FlexLinkModel) -> None:
    # The brief allows 0.3 %; PHYSICS.md says a 3-mode model lands within 0.05 %.
    np.testing.assert_allclose(model3.system_omegas, [58.8435, 137.5992, 297.0498], rtol=3e-3)
    np.testing.assert_allclose(model3.system_omegas, [58.8435, 137.5992, 297.0498], rtol=5e-4)


def test_system_frequencies_converge_with_more_modes() -> None:
    target = np.array([58.8435, 137.5992, 297.0498])
    omegas = [FlexLinkModel(n_modes=n).system_omegas[:3] for n in (3, 5, 10, 20)]
    # Assumed modes converge from above (Rayleigh–Ritz): each added mode lowers every ω.
    for coarse, fine in zip(omegas, omegas[1:], strict=False):
        assert np.all(fine <= coarse + 1e-12)
    steps = [np.abs(b - a).max() for a, b in zip(omegas, omegas[1:], strict=False)]
    assert steps[0] > steps[1] > steps[2]
    # 20 modes reproduce the reference to its printed digits (±5e-5 rad/s → ~1e-6).
    np.testing.assert_allclose(omegas[-1], target, rtol=2e-6)


def test_zeros_of_torque_to_hub_angle_are_the_clamped_free_frequencies() -> None:
    model = FlexLinkModel(n_modes=5)
    np.testing.assert_allclose(model.transfer_zeros(), model.clamped_free_omegas, rtol=1e-10)
    # Cross-check numerically: the τ→θ transfer function's numerator vanishes at jωᵢ.
    A, B = model.A, model.B
    C = model.output_matrix("hub_angle")
    undamped = FlexLinkModel(FlexLinkParams(hub_friction=0.0, damping_ratios=(0.0,)), n_modes=5)
    A, B = undamped.A, undamped.B
    for w in undamped.clamped_free_omegas[:3]:
        g = C @ np.linalg.solve(1j * w * np.eye(A.shape[0]) - A, B)
        g_near = C @ np.linalg.solve(1j * w * 1.01 * np.eye(A.shape[0]) - A, B)
        assert abs(g[0, 0]) < 1e-6 * abs(g_near[0, 0])


def test_energy_conserved_without_damping_or_torque() -> None:
    params = FlexLinkParams(hub_friction=0.0, damping_ratios=(0.0,))
    model = FlexLinkModel(params, 5)
    plant = Plant(model, 1e-3)
    plant.reset(0.2, [0.02, -0.004, 0.001, 0.0, 0.0], hub_rate=0.5)
    e0 = model.energy(plant.state)
    energies = []
    for _ in range(10_000):  # 10 s
        plant.step(0.0)
        energies.append(model.energy(plant.state))
    assert np.abs(np.array(energies) / e0 - 1).max() < 1e-6


def test_angular_momentum_conserved_without_hub_friction() -> None:
    # Modal damping stays on: it is internal, so it cannot change the angular momentum.
    params = FlexLinkParams(hub_friction=0.0, damping_ratios=(0.02,))
    model = FlexLinkModel(params, 3)
    plant = Plant(model, 1e-3)
    plant.reset(0.0, [0.05, 0.0, 0.0], hub_rate=1.0)
    h0 = model.angular_momentum(plant.state)
    e0 = model.energy(plant.state)
    for _ in range(10_000):
        plant.step(0.0)
    assert model.angular_momentum(plant.state) == pytest.approx(h0, rel=1e-9)
    assert model.energy(plant.state) < e0  # while the modal damping did dissipate energy


def test_a_tip_payload_lowers_the_frequencies() -> None:
    bare = FlexLinkModel(n_modes=5)
    loaded = FlexLinkModel(FlexLinkParams(payload_mass=0.1, payload_inertia=1e-5), 5)
    assert np.all(loaded.system_omegas[:3] < bare.system_omegas[:3])
    assert loaded.M[0, 0] == pytest.approx(bare.M[0, 0] + 0.1 + 1e-5)
    # A light payload converges to the end-mass boundary-condition answer as modes grow:
    # with 5 vs 10 modes the first system frequency agrees to 0.1 %.
    ten = FlexLinkModel(FlexLinkParams(payload_mass=0.1, payload_inertia=1e-5), 10)
    assert ten.system_omegas[0] == pytest.approx(loaded.system_omegas[0], rel=1e-3)


def test_paper_reduced_model_is_explicit_and_different(model3: FlexLinkModel) -> None:
    reduced = FlexLinkModel(n_modes=3, variant="paper_reduced")
    assert reduced.variant == "paper_reduced"
    p = reduced.params
    assert reduced.M[0, 0] == pytest.approx(p.hub_inertia + p.linear_density / 2)
    # Decoupled: its modes ring at the clamped-free ω, not at the system frequencies.
    np.testing.assert_allclose(reduced.system_omegas, reduced.clamped_free_omegas, rtol=1e-10)
    np.testing.assert_allclose(reduced.paper_n, 2 * model3.coupling / p.linear_density)
    with pytest.raises(ValueError, match="variant"):
        FlexLinkModel(variant="lagrangian")  # type: ignore[arg-type]


def test_named_outputs(model3: FlexLinkModel) -> None:
    s = np.zeros(model3.n_states)
    s[0] = 0.3
    s[1:4] = [0.01, 0.002, 0.0005]
    tip = 0.01 - 0.002 + 0.0005  # φᵢ(L) = (−1)^{i+1}
    assert (model3.output_matrix("tip_deflection") @ s)[0] == pytest.approx(tip)
    assert (model3.output_matrix("tip_angle") @ s)[0] == pytest.approx(0.3 + tip / 1.0)
    strains = model3.output_matrix("strain") @ s
    assert strains.shape == (3,)
    expected_root = model3.params.flexural_rigidity * (model3.modes.root_curvature @ s[1:4])
    assert (model3.output_matrix("root_moment") @ s)[0] == pytest.approx(expected_root)
    ymir = model3.output_matrix("y_mir", modal_weights=[1, 1, 1]) @ s
    assert ymir[0] == pytest.approx(1.0 * 0.3 - (0.01 + 0.002 + 0.0005))
    with pytest.raises(ValueError, match="unknown output"):
        model3.output_matrix("elbow")


def test_batch_plant_matches_single_plants() -> None:
    models = [FlexLinkModel(FlexLinkParams(hub_inertia=j), 3) for j in (2e-3, 3e-3, 5e-3)]
    batch = BatchPlant(models, 1e-3)
    singles = [Plant(m, 1e-3) for m in models]
    rng = np.random.default_rng(1)
    torques = rng.normal(size=(200, 3))
    for u in torques:
        batch.step(u)
        for plant, uj in zip(singles, u, strict=True):
            plant.step(uj)
    np.testing.assert_allclose(batch.states, [p.state for p in singles], rtol=1e-12, atol=1e-15)
    shared = BatchPlant(models[0], 1e-3, n=4)
    shared.reset(np.tile(singles[0].state * 0, (4, 1)))
    for u in torques[:, 0]:
        shared.step(np.full(4, u))
    ref = Plant(models[0], 1e-3)
    for u in torques[:, 0]:
        ref.step(u)
    np.testing.assert_allclose(shared.states[2], ref.state, rtol=1e-12, atol=1e-15)


def test_plant_is_deterministic_and_resets(model3: FlexLinkModel) -> None:
    plant = Plant(model3, 1e-3)
    plant.reset(0.1, [0.01, 0, 0])
    first = [plant.step(0.5).copy() for _ in range(50)]
    plant.reset(0.1, [0.01, 0, 0])
    second = [plant.step(0.5).copy() for _ in range(50)]
    np.testing.assert_array_equal(first, second)
    assert plant.t == pytest.approx(0.05)
    with pytest.raises(ValueError, match="modal"):
        plant.reset(0.0, [0.1, 0.2])


@pytest.mark.parametrize("steps", [1, 31, 32, 1001])
def test_replayed_states_equal_stepping_the_plant(model3: FlexLinkModel, steps: int) -> None:
    plant = Plant(model3, 1e-3)
    plant.reset(0.3, np.array([2e-3, -1e-4, 0.0]))
    s0 = plant.state.copy()
    torques = 2.0 * np.sin(0.37 * np.arange(steps)) + np.where(np.arange(steps) % 7 == 0, 3.0, 0.0)
    stepped = []
    for u in torques:
        stepped.append(plant.state.copy())
        plant.step(u)
    replayed = replay_states(plant.Phi, plant.Gamma, s0, torques, block=32)
    assert replayed.shape == (steps, model3.n_states)
    np.testing.assert_allclose(replayed, np.array(stepped), rtol=0, atol=1e-10)
