"""The paper presets: one short run end to end (PNG + JSON), and the preset table."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from controlcore.experiments import PRESETS, run_preset, servo_held_hub_frequencies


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
    metrics = run_preset("fig8_fft", tmp_path, duration=6.0)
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
