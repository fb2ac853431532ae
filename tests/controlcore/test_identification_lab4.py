"""Lab 4's handout numbers (docs/labs/lab4_identify.md), from its script's commands.

Expectations are independent of the identification code: the true rig's modes are the
eigenvalues of its own 5-mode model (numpy, here), the payload is the one the rig was given,
and stability in time is what the sampled loop's spectral radius predicts. The identification
is computed once (the script caches it) and shared by the four commands.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from controlcore.model import FlexLinkModel
from controlcore.params import FlexLinkParams

LABS = Path(__file__).resolve().parents[2] / "docs" / "labs"


@pytest.fixture(scope="module")
def lab4() -> ModuleType:
    sys.path.insert(0, str(LABS))  # the script imports labkit as a sibling
    spec = importlib.util.spec_from_file_location("lab4_identify", LABS / "lab4_identify.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _true_hz(payload: float) -> np.ndarray:
    ev = np.linalg.eigvals(FlexLinkModel(FlexLinkParams(payload_mass=payload), 5).A)
    return np.sort(np.abs(ev[ev.imag > 1e-6]))[:3] / (2 * np.pi)


def test_q1_q2_the_modes_move_with_the_payload_and_the_design_misses_them(lab4) -> None:
    out = lab4.main(["identify"])
    assert out["experiment_s"] <= 60.0
    found = np.array([m["frequency_hz"] for m in out["modes"]])
    # The handout quotes 7.815 / 19.522 / 41.524 Hz: the true rig to < 0.01 %.
    np.testing.assert_allclose(found, _true_hz(0.05), rtol=1e-4)
    np.testing.assert_allclose(found, [7.815, 19.522, 41.524], atol=1e-3)
    # The nominal design (9.37 / 21.91 / 47.30 Hz) is far outside every interval.
    for m in out["modes"]:
        assert not m["design_in_ci95"]
        assert abs(m["design_frequency_hz"] / m["frequency_hz"] - 1) > 0.1
        assert m["zeta"] == pytest.approx(m["true_zeta"], rel=0.2)
    assert out["torque_peak_nm"] < 0.25 and out["hub_angle_peak_rad"] < 0.05  # a safe test


def test_q3_the_fit_finds_the_payload(lab4) -> None:
    out = lab4.main(["adopt"])
    fitted = out["fitted"]
    assert fitted["payload_mass"] == pytest.approx(0.05, abs=2e-3)
    assert fitted["hub_inertia"] == pytest.approx(FlexLinkParams().hub_inertia, rel=0.02)
    assert fitted["youngs_modulus"] == pytest.approx(68e9, rel=5e-3)
    assert out["max_omega_error_rel"] < 1e-4


def test_q4_q5_designed_on_the_adopted_model_the_laws_are_stable_in_margins_and_time(lab4):
    out = lab4.main(["redesign"])
    for law, row in out.items():
        assert row["adopted_design"]["stable"], law
        assert row["adopted_design"]["spectral_radius"] < 1.0
    ver = lab4.main(["verify", "--law", "lqr"])
    assert ver["adopted_design"]["mode_at_end"] == "IDLE"
    assert ver["adopted_design"]["reason"] == "run complete"
    # Time agrees with the eigenvalues: an unstable nominal design is stopped by the
    # supervisor; a stable one completes.
    nominal_unstable = not out["lqr"]["nominal_design"]["stable"]
    assert (ver["nominal_design"]["mode_at_end"] == "FAULT") == nominal_unstable
