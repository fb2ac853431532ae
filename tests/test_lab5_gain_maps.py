"""Lab 5 (docs/labs/lab5_gain_maps.md): its commands give the answers the handout states.

Independent expectations: the stability edge from ``margins()`` of single controllers
(bisected by the script's ``boundary``, not read off the map), and the real control loop
(``run_experiment``, loop engine with its supervisor) for the three points the map predicts.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

LABS = Path(__file__).resolve().parents[1] / "docs" / "labs"
sys.path.insert(0, str(LABS))  # the script imports its shared labkit as a sibling


@pytest.fixture(scope="module")
def lab5() -> ModuleType:
    spec = importlib.util.spec_from_file_location("lab5_gain_maps", LABS / "lab5_gain_maps.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_q1_stable_region_and_its_edge(lab5: ModuleType, tmp_path: Path) -> None:
    out = lab5.main(["map", "--out", str(tmp_path)])
    assert out["points"] == 144
    edges = {kp: lab5.main(["boundary", "--kp", str(kp)]) for kp in (0.5, 3.0, 6.0)}
    # the handout: the edge at kp = 3 is kd = 0.5820 to 1e-4 ...
    assert edges[3.0]["kd_stable_below"] == pytest.approx(0.5820, abs=1e-4)
    # ... where the delay margin is the rig's 1 ms (to the bisection's 0.1 µs-ish step)
    assert edges[3.0]["margins_at_edge"]["delay_margin_s"] == pytest.approx(1e-3, abs=2e-6)
    kd_grid = np.linspace(0.02, 1.2, 12)
    for kp, edge in edges.items():
        col = out["columns"][f"kp={kp:.4g}"]
        # the map's last stable / first unstable kd bracket margins()' edge at every kp
        assert col["last_stable_kd"] < edge["kd_stable_below"] < col["first_unstable_kd"]
    # every kp column has the same edge, so the stable points are the rows below it
    assert out["stable_points"] == 12 * int(np.sum(kd_grid < edges[3.0]["kd_stable_below"]))
    assert out["stable_points"] == 72
    assert (tmp_path / "lab5_map.png").read_bytes()[:4] == b"\x89PNG"
    fast = out["fastest_completing_stable"]  # Q4
    assert (fast["kp"], round(fast["kd"], 3)) == (1.5, 0.556)
    assert fast["settling_time_s"] == pytest.approx(0.874, abs=1e-9)
    assert fast["kd"] < edges[3.0]["kd_stable_below"]  # on the last stable row


def test_q2_q3_predictions_match_the_real_loop(lab5: ModuleType) -> None:
    """Prediction (batch engine) against the loop engine: the same model, so the same
    numbers to 1e-9 (test_batch.py: torques agree to 1e-8 N·m with the delay)."""
    out = lab5.main(["run"])
    for key, both in out.items():
        p, m = both["predicted"], both["measured"]
        assert p["mode_at_end"] == m["mode_at_end"], key
        assert p["reason"] == m["reason"], key
        if p["mode_at_end"] == "IDLE":
            assert p["settling_time_s"] == pytest.approx(m["settling_time_s"], abs=1e-9)
            assert p["overshoot"] == pytest.approx(m["overshoot"], rel=1e-9)
        assert p["peak_tip_deflection_m"] == pytest.approx(m["peak_tip_deflection_m"], rel=1e-9)
    a, b, c = (out[k]["predicted"] for k in ("kp=3,kd=0.3", "kp=3,kd=0.7", "kp=6,kd=0.02"))
    assert a["stable"] and a["mode_at_end"] == "IDLE"
    assert a["settling_time_s"] == pytest.approx(2.311, abs=1e-9)
    assert a["overshoot"] == pytest.approx(42.8, abs=0.05)
    # B: linearly unstable, yet its run completes and settles fastest of the three
    assert not b["stable"] and b["spectral_radius"] > 1.0 and b["mode_at_end"] == "IDLE"
    assert b["settling_time_s"] == pytest.approx(0.878, abs=1e-9)
    assert b["settling_time_s"] < a["settling_time_s"]
    # C: stable, but the tip limit trips 28 ms in
    assert c["stable"] and c["mode_at_end"] == "FAULT" and "tip deflection" in c["reason"]
    assert c["fault_time_s"] == pytest.approx(0.028, abs=1e-9)


def test_q3_b_completes_10_s_though_unstable(lab5: ModuleType) -> None:
    out = lab5.main(["run", "--point", "3,0.7", "--duration", "10"])["kp=3,kd=0.7"]
    assert not out["predicted"]["stable"]
    assert out["measured"]["mode_at_end"] == "IDLE" and out["measured"]["duration_run_s"] == 10.0
