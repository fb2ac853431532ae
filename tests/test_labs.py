"""The lab scripts run as printed (quick variants) and show what the handouts claim."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

LABS = Path(__file__).resolve().parents[1] / "docs" / "labs"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, LABS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    assert spec.loader is not None
    spec.loader.exec_module(module)
    return module


def test_lab1_identifies_the_hub_inertia() -> None:
    report = _load("lab1_modes").main(["--quick"])
    assert len(report["fft_peaks_hz"]) == 3
    assert report["fit"]["hub_inertia_kg_m2"] == pytest.approx(0.0125, rel=0.05)


def test_lab2_strain_feedback_vibrates_less_than_joint_pd() -> None:
    out = _load("lab2_pd_vs_strain").main(["--quick"])
    pd, sf = out["joint_pd"], out["strain_feedback"]
    assert sf["peak_tip_deflection"] < pd["peak_tip_deflection"]
    assert sf["settling_time"] < pd["settling_time"]


def test_lab3_larger_weights_damp_the_tip() -> None:
    rows = _load("lab3_passivity_weights").main(["--quick", "--weights", "0.25", "2"])
    assert rows["k=2"]["peak_tip_deflection"] < rows["k=0.25"]["peak_tip_deflection"]
