"""The lab exercises' commands run as printed and give the answers the handouts ask for.

Each test runs one exercise's script command (``main([...])``, the same entry point as the
command line) and checks the numbers students are asked to find against an independent
expectation: a hand calculation, the reference numbers of docs/physics.md, or an inequality
the physics guarantees. Durations are the shortest the question allows (the loop engine runs
about 1 s of virtual time per wall second on a loaded 2-core machine).
"""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path
from types import ModuleType

import pytest

LABS = Path(__file__).resolve().parents[1] / "docs" / "labs"
sys.path.insert(0, str(LABS))  # the scripts import their shared labkit as a sibling


def _load(name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, LABS / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def lab2() -> ModuleType:
    return _load("lab2_pd_vs_strain")


# --- Lab 2 -----------------------------------------------------------------------------------
def test_lab2_q1_strain_feedback_settles_first_and_bends_less(lab2: ModuleType) -> None:
    out = lab2.main(["compare", "--duration", "2"])
    pd, sf = out["joint_pd"], out["strain_feedback"]
    assert pd["mode_at_end"] == sf["mode_at_end"] == "IDLE"
    # Energy argument: g·M0 feeds the beam's bending back into the hub torque, so the beam's
    # energy is drained faster: less peak deflection and an earlier 2 % settling.
    assert sf["peak_tip_deflection_m"] < 0.9 * pd["peak_tip_deflection_m"]
    assert sf["settling_time_s"] < pd["settling_time_s"]
    # docs/physics.md: default strain feedback settles in 1.017 s at 1 ms (with gauge noise;
    # the default rig is noise-free): 5 % covers the difference.
    assert sf["settling_time_s"] == pytest.approx(1.017, rel=0.05)


def test_lab2_q2_g_range_from_the_sampled_loop(lab2: ModuleType) -> None:
    out = lab2.main(["margins", "--g", "-0.3", "1", "3.5"])
    for g, row in out.items():
        obs, filt = row["observer_1ms"], row["filtered_0ms"]
        # Inside the allowed range both estimates are stable (docs/physics.md: filtered
        # -0.4 < g < 3.55 at 0 ms, observer -1 < g < 5.1 at 1 ms) ...
        assert obs["stable"] and filt["stable"], g
        assert filt["spectral_radius"] < 1.0 and obs["spectral_radius"] < 1.0
        # ... but only the observer-fed law survives the rig's 1 ms: the filtered law's delay
        # margin is below it for every g, the observer's several ms above it.
        assert filt["delay_margin_s"] < 1e-3 < 4e-3 < obs["delay_margin_s"], g
    # The filtered law's delay margin shrinks towards both ends of the range (it loses
    # stability just outside them): g = 1 has the widest of the three.
    d = {g: row["filtered_0ms"]["delay_margin_s"] for g, row in out.items()}
    assert d["g=1"] > d["g=-0.3"] and d["g=1"] > d["g=3.5"]
    # docs/physics.md: the paper's loop (g = 1) has a 0.31 ms delay margin (scan step ~10 us).
    assert d["g=1"] == pytest.approx(0.31e-3, abs=0.02e-3)


def test_lab2_q2_the_api_refuses_g_below_the_bound(lab2: ModuleType) -> None:
    out = lab2.main(["refused", "--g", "-1.2"])
    assert out["status"] == 422
    assert out["field"] == "controller.gains.g"
    assert "-0.35" in out["message"]  # the documented lower bound of g
    assert lab2.main(["refused", "--g", "-0.3"])["status"] == 200


def test_lab2_q3_paper_preset_limit_cycles_at_1ms_defaults_hold(lab2: ModuleType) -> None:
    out = lab2.main(["presets", "--duration", "1.5"])
    paper, robust = out["paper"], out["robust"]
    # docs/physics.md: the paper's loop at 1 ms is unstable, |lambda| = 1.008, and the
    # supervisor faults on the +-5 N m oscillation.
    assert paper["margins"]["spectral_radius"] == pytest.approx(1.008, abs=0.002)
    assert not paper["margins"]["stable"]
    assert paper["run"]["mode_at_end"] == "FAULT"
    assert paper["run"]["duration_run_s"] < 1.5
    assert paper["run"]["saturated_fraction"] > 0.1
    assert paper["run"]["tail_torque_rms_nm"] > 1.0
    # The observer-fed defaults: stable, 5.8 ms delay margin (docs/physics.md), run complete,
    # torque at rest two orders of magnitude below the limit cycle's.
    assert robust["margins"]["stable"]
    assert robust["margins"]["delay_margin_s"] == pytest.approx(5.8e-3, abs=0.1e-3)
    assert robust["run"]["mode_at_end"] == "IDLE"
    assert robust["run"]["tail_torque_rms_nm"] < 0.05
    assert not math.isnan(robust["run"]["settling_time_s"])
