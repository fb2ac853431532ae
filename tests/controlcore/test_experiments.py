"""The paper presets: one short run end to end (PNG + JSON), and the preset table."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from controlcore.experiments import (
    FIG10_GAINS,
    PRESETS,
    SPECS,
    run_preset,
    servo_held_hub_frequencies,
)
from controlcore.simrig import DEFAULT_TRANSPORT_DELAY_S
from server.plots import write_preset_figure


def test_presets_cover_figures_7_to_11() -> None:
    figures = {p.figure.split(" ")[0] + " " + p.figure.split(" ")[1] for p in PRESETS.values()}
    assert {"Fig. 7", "Fig. 8", "Fig. 9", "Fig. 10", "Fig. 11"} <= figures
    for preset in PRESETS.values():
        assert preset.paper, preset.name  # each carries the paper's reported values


def test_the_servo_held_hub_explains_the_papers_fft_peaks() -> None:
    f = servo_held_hub_frequencies()[:3]
    # PHYSICS.md §4: I_h ≈ 0.0125 kg·m², k ≈ 27 N·m/rad give 1.95 / 8.81 / 17.6 Hz against the
    # paper's 1.98 / 8.6 / 19.07 Hz: within 3 % for the first two, 8 % for the third.
    assert f[0] == pytest.approx(1.98, rel=0.03)
    assert f[1] == pytest.approx(8.6, rel=0.03)
    assert f[2] == pytest.approx(19.07, rel=0.08)


def test_fft_preset_writes_png_and_json_and_finds_the_servo_modes(tmp_path: Path) -> None:
    metrics = run_preset("fig8_fft", tmp_path, duration=6.0, plot=write_preset_figure)
    png, doc = tmp_path / "fig8_fft.png", tmp_path / "fig8_fft.json"
    assert png.stat().st_size > 10_000  # a real plot, not an empty canvas
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    data = json.loads(doc.read_text())
    assert data["metrics"] == metrics
    assert data["paper"]["peak_frequencies_hz"] == [1.98, 8.6, 19.07]
    peaks = metrics["peak_frequencies_hz"]
    model = metrics["model_frequencies_hz"]
    # A 6 s record has 0.17 Hz bins (shorter ones let the Hann window hide the fast-decaying
    # second mode behind side lobes); the refined peaks land within 2 % of the linear model's
    # closed-loop frequencies for the two strong modes.
    assert peaks[0] == pytest.approx(model[0], rel=0.02)
    assert peaks[1] == pytest.approx(model[1], rel=0.02)


def test_unknown_preset_names_the_choices(tmp_path: Path) -> None:
    with pytest.raises(KeyError, match="fig9_passivity_step"):
        run_preset("fig12", tmp_path)


def test_presets_write_json_without_a_plotter_and_say_which_rig(tmp_path: Path) -> None:
    metrics = run_preset("fig11_strain_feedback_step", tmp_path, duration=1.5)
    assert not (tmp_path / "fig11_strain_feedback_step.png").exists()
    doc = json.loads((tmp_path / "fig11_strain_feedback_step.json").read_text())
    assert doc["metrics"] == metrics and "png" not in doc
    setup = doc["setup"]
    assert setup["engine"] == "loop" and setup["truth_modes"] == 5 and setup["design_modes"] == 3
    assert setup["rig"] == {
        "delay_s": DEFAULT_TRANSPORT_DELAY_S,
        "encoder_counts_per_rev": 4096,
        "gauge_noise_v": 0.0,
    }
    # issue 12 item 8: the paper-faithful gains beside the defaults, with the rig they ran on
    paper = metrics["paper_gains"]
    assert paper["gains"]["estimate"] == "filtered" and paper["gains"]["kp"] == 3.0
    assert paper["rig"]["delay_s"] == 0.0
    assert paper["tip"]["rise_time"] == pytest.approx(metrics["tip"]["rise_time"], rel=0.05)


def test_the_cli_sine_preset_is_fig10s_experiment() -> None:
    """Issue 14 item 3: `--preset passivity_pid_sine` tracked 0.32 rad for 0.2617 because it
    ran the default feed-forward (filtered reference, β = 0.5 s: at 2 rad/s half the inertia
    torque and 90° early) and modal weights 1; Fig. 10 uses the reference's acceleration and
    weights 3. Both now run SPECS["passivity_pid_sine"]."""
    spec = SPECS["passivity_pid_sine"]
    assert spec.controller.gains == FIG10_GAINS
    assert spec.reference.amplitude == 0.2617
    assert spec.reference.frequency_hz == pytest.approx(1 / 3.141592653589793)
