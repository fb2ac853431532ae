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

import numpy as np
import pytest

from devkit.live_server import LiveServer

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
    out = lab2.main(["compare", "--duration", "2.5"])
    pd, sf = out["joint_pd"], out["strain_feedback"]
    assert sf["mode_at_end"] == "IDLE"
    # Energy argument: g·M0 feeds the beam's bending back into the hub torque, so the beam's
    # energy is drained faster: less peak deflection and an earlier 2 % settling.
    assert sf["peak_tip_deflection_m"] < 0.9 * pd["peak_tip_deflection_m"]
    assert sf["settling_time_s"] < pd["settling_time_s"]
    # docs/physics.md: default strain feedback settles in 1.017 s at 1 ms (with gauge noise;
    # the default rig is noise-free): 5 % covers the difference.
    assert sf["settling_time_s"] == pytest.approx(1.017, rel=0.05)
    # After the move: joint PD's sampled loop is unstable at 1 ms (its rate feedback drives
    # mode 4 through the delay; its delay margin is below the rig's delay), so its torque
    # grows while strain feedback's observer-fed loop rests.
    assert not pd["margins"]["stable"] and pd["margins"]["delay_margin_s"] < 1e-3
    assert sf["margins"]["stable"]
    assert pd["tail_torque_rms_nm"] > 10 * sf["tail_torque_rms_nm"]
    # ... until the supervisor stops it (noise-free virtual-time run: deterministic): its
    # slow-divergence check sees the torque above 30 Hz (mode 4, 89.7 Hz) grow, 1.4 s in,
    # before the chatter check's 1 N·m would (2.2 s).
    assert pd["mode_at_end"] == "FAULT"
    assert pd["reason"].startswith("slow divergence: torque above 30 Hz growing")
    assert 1.0 < pd["duration_run_s"] < 2.2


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


def test_lab2_q2_the_api_refuses_g_below_the_bound(lab2: ModuleType, live: LiveServer) -> None:
    """Against a real server's answer; the script's offline check must say the same."""
    url = ["--url", live.url]
    served = lab2.main(["refused", "--g", "-1.2", *url])
    assert served["status"] == 422
    assert served["field"] == "controller.gains.g"
    assert "-0.35" in served["message"]  # the documented lower bound of g
    assert lab2.main(["refused", "--g", "-0.3", *url])["status"] == 200
    offline = lab2.main(["refused", "--g", "-1.2"])
    assert (offline["status"], offline["field"]) == (served["status"], served["field"])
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


# --- Lab 1 -----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def lab1() -> ModuleType:
    return _load("lab1_modes")


def test_lab1_q1_the_servo_held_beam_rings_below_the_hub_free_modes(lab1: ModuleType) -> None:
    out = lab1.main(["fft", "--duration", "4"])
    assert out["mode_at_end"] == "IDLE"
    peaks, model = out["fft_peaks_hz"]["strain_0"], out["servo_model_hz"]
    assert out["fft_peaks_hz"]["hub_angle"] == pytest.approx(peaks, abs=0.01)
    first = peaks[0]
    # The servo-held model's frequencies: the FFT bin is 1/4 s = 0.25 Hz and the peak's
    # parabola refinement puts a clean ringing within a fraction of a bin; the model has no
    # transport delay, and 1 ms is 9 degrees of lag in the servo's spring at 25 Hz, which
    # moves the upper peaks by up to 2 %: 3 % covers both.
    assert first == pytest.approx(model[0], abs=0.1)
    assert peaks == pytest.approx(model, rel=0.03)
    # A hub on a 25 N m/rad spring is softer than a clamp, so the first servo-held mode is
    # below the clamped-free beam's 16.1725 rad/s = 2.574 Hz (docs/physics.md) and far below
    # the hub-free 58.85 rad/s = 9.37 Hz the Model panel lists.
    assert first < 16.1725 / (2 * math.pi)
    assert out["hub_free_hz"][0] == pytest.approx(58.8435 / (2 * math.pi), abs=0.01)


def test_lab1_q2_fit_of_the_papers_peaks(lab1: ModuleType) -> None:
    out = lab1.main(["fit"])
    # docs/physics.md: I_h ~ 0.0125 kg m^2, k ~ 26.7 N m/rad -> 1.94 / 8.77 / 17.63 Hz.
    assert out["hub_inertia_kg_m2"] == pytest.approx(0.0125, rel=0.01)
    assert out["stiffness_nm_per_rad"] == pytest.approx(26.7, rel=0.01)
    assert out["predicted_hz"] == pytest.approx([1.94, 8.77, 17.63], abs=0.01)
    errors = out["relative_error_per_peak"]
    assert max(errors) == errors[2]  # the third peak fits worst (7.5 %)
    # About 4.6 times Table 1's 27.059e-4 kg m^2.
    assert out["hub_inertia_kg_m2"] / 27.059e-4 == pytest.approx(4.6, abs=0.1)


def test_lab1_q3_the_heavier_hub_reproduces_the_papers_spectrum(lab1: ModuleType) -> None:
    out = lab1.main(["fft", "--hub-inertia", "0.0125", "--stiffness", "26.7", "--duration", "5"])
    # With the identified rig the FFT finds docs/physics.md's fitted 1.94 / 8.77 / 17.63 Hz:
    # 0.1 Hz = half the 0.2 Hz bin (the light kd = 0.05 and the 1 ms delay move them less).
    assert out["fft_peaks_hz"]["strain_0"][:3] == pytest.approx([1.94, 8.77, 17.63], abs=0.1)
    model = lab1.main(["model", "--hub-inertia", "0.0125"])
    assert model["before_hz"] == pytest.approx([9.365, 21.90, 47.28], abs=0.01)
    # A heavier hub pins the beam's root more: every hub-free mode moves down, towards the
    # clamped-free 2.57 / 16.13 / 45.17 Hz.
    for before, after, clamped in zip(
        model["before_hz"], model["after_hz"], (2.574, 16.131, 45.166), strict=True
    ):
        assert clamped < after < before


# --- Lab 3 -----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def lab3() -> ModuleType:
    return _load("lab3_passivity_weights")


def test_lab3_q1_q2_larger_weights_bend_less_and_move_the_hub_more(lab3: ModuleType) -> None:
    rows = lab3.main(["weights", "--weights", "0.25", "3", "--duration", "1.2"])
    small, large = rows["k=0.25"], rows["k=3"]
    assert small["mode_at_end"] == large["mode_at_end"] == "IDLE"
    # The paper's trade-off: less vibration ...
    assert large["peak_tip_deflection_m"] < 0.8 * small["peak_tip_deflection_m"]
    # ... for more rigid motion: the hub overshoots the 1.57 rad target with the large weight
    # (by more than 2 %), and stays below it with the small one.
    assert large["peak_hub_angle_rad"] > 1.02 * 1.57
    assert small["peak_hub_angle_rad"] < 1.57


def test_lab3_q3_paper_gains_survive_0_62_ms_of_delay(lab3: ModuleType) -> None:
    out = lab3.main(["margins", "--delays", "0.0005", "0.001"])
    paper, robust = out["paper"], out["robust"]
    # docs/physics.md: the paper's loop has a 0.62 ms delay margin and |lambda| = 1.003 at
    # 1 ms; the observer-fed default designed for 1 ms has 6.3 ms.
    assert paper["delay=0.5ms"]["stable"] and not paper["delay=1ms"]["stable"]
    assert paper["delay=1ms"]["spectral_radius"] == pytest.approx(1.003, abs=0.001)
    assert paper["delay=1ms"]["delay_margin_s"] == pytest.approx(0.62e-3, abs=0.02e-3)
    # consistent with the bracket: stable at 0.5 ms, unstable at 1 ms
    assert 0.5e-3 < paper["delay=1ms"]["delay_margin_s"] < 1e-3
    assert robust["delay=1ms"]["stable"]
    assert robust["delay=1ms"]["delay_margin_s"] == pytest.approx(6.3e-3, abs=0.1e-3)


def test_lab3_q4_unmodelled_modes_halve_the_papers_delay_margin(lab3: ModuleType) -> None:
    out = lab3.main(["modes", "--modes", "3", "5"])
    three, five = out["3_modes"], out["5_modes"]
    # On a plant with only the three modes the estimate models, the paper's loop has about
    # twice the delay margin it has once modes 4 and 5 leak into the three gauges.
    assert three["paper_0ms"]["delay_margin_s"] > 1.8 * five["paper_0ms"]["delay_margin_s"]
    assert five["paper_0ms"]["delay_margin_s"] < 1e-3 < three["paper_0ms"]["delay_margin_s"]
    # The observer-fed default hardly notices (its torque noise model keeps modes 4-5 out).
    assert three["robust_1ms"]["delay_margin_s"] == pytest.approx(
        five["robust_1ms"]["delay_margin_s"], rel=0.02
    )


def test_lab1_csv_peaks_resample_a_record_with_gaps(lab1: ModuleType, tmp_path: Path) -> None:
    # A recorded 8 s run at 1 kHz ringing at 1.94 and 8.77 Hz, 10 % of its rows missing (the
    # CSV keeps each row's own t): resampling on t finds the tones; reading the rows as
    # 1 ms apart shortens the record by 10 % and raises every frequency by 1/0.9.
    rng = np.random.default_rng(1)
    t = np.arange(0.0, 8.0, 1e-3)
    x = 1e-4 * np.sin(2 * np.pi * 1.94 * t) + 4e-5 * np.sin(2 * np.pi * 8.77 * t)
    keep = np.sort(rng.choice(t.size, size=int(0.9 * t.size), replace=False))
    path = tmp_path / "run-000001.csv"
    rows = "\n".join(f"{a:.6f},{b:.6e}" for a, b in zip(t[keep], x[keep], strict=True))
    path.write_text("t [s],strain_0 [1]\n" + rows + "\n")
    out = lab1.main(["csv", str(path)])
    assert out["gaps"] > 100
    assert out["peaks_hz"][:2] == pytest.approx([1.94, 8.77], abs=0.03)  # half of 1/8 s bins
    assert out["naive_peaks_hz"][0] == pytest.approx(1.94 / 0.9, abs=0.05)
