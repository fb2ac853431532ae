"""GET /api/runs/compare against metrics computed here, from the CSVs, by hand-written code.

Definitions (the table's): the RUNNING rows (mode == 1), time from the first of them; rise time
= time between the tip angle's first crossings of 10 % and 90 % of the step, linearly
interpolated between samples; settling = the first sample after the last one outside ±2 % of
the step; overshoot = the largest excursion past the target in % of the step; peaks of |τ| and
|ŵ(L)|; RMS of reference − angle.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from recorded_runs import SCHEMA, RunSpec, client_for, make_recorder, record_run, write_runs

SPECS = (
    RunSpec(kp=1.5, kd=0.6, gain_change_at=500),
    RunSpec(kp=4.0, kd=0.9),
    RunSpec(kp=8.0, kd=1.2, amplitude=0.2, start=0.2),
)


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_runs(tmp_path_factory.mktemp("runs"), SPECS)


@pytest.fixture(scope="module")
def app_client(data_dir: Path) -> Iterator[httpx.Client]:
    with client_for(data_dir) as client:
        yield client


def crossing(t: np.ndarray, progress: np.ndarray, level: float) -> float:
    k = next(i for i, p in enumerate(progress) if p >= level)
    if k == 0:
        return float(t[0])
    p0, p1 = progress[k - 1], progress[k]
    return float(t[k - 1] + (level - p0) / (p1 - p0) * (t[k] - t[k - 1]))


def rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x**2)))


def expected_metrics(data_dir: Path, run_id: int, spec: RunSpec) -> dict[str, float]:
    rows = np.loadtxt(data_dir / f"run-{run_id:06d}" / "samples.csv", delimiter=",", skiprows=1)
    col = {name: rows[:, k] for k, name in enumerate(SCHEMA.names)}
    running = col["mode"] == 1
    col = {k: v[running] for k, v in col.items()}
    t = col["t"] - col["t"][0]
    after = t >= spec.start
    ta, tip = t[after], col["tip_angle"][after]
    progress = tip / spec.amplitude  # from 0 (offset) to 1 (target)
    outside = np.flatnonzero(np.abs(tip - spec.amplitude) > 0.02 * spec.amplitude)
    return {
        "rise_time_s": crossing(ta, progress, 0.9) - crossing(ta, progress, 0.1),
        "settling_time_s": float(ta[outside[-1] + 1] - spec.start),
        "overshoot_pct": max(0.0, 100 * (tip.max() - spec.amplitude) / spec.amplitude),
        "peak_tip_deflection_m": float(np.abs(col["tip_deflection"]).max()),
        "peak_torque_nm": float(np.abs(col["torque"]).max()),
        "rms_tracking_error_tip_rad": rms(col["reference"] - col["tip_angle"]),
        "rms_tracking_error_hub_rad": rms(col["reference"] - col["hub_angle"]),
        "duration_s": float(t[-1] + t[1] - t[0]),
    }


def test_compare_table_matches_metrics_from_the_csvs(
    app_client: httpx.Client, data_dir: Path
) -> None:
    r = app_client.get("/api/runs/compare", params={"ids": "3,1,2"})
    assert r.status_code == 200, r.text
    table = r.json()
    order = [3, 1, 2]  # the order asked for is the order of the columns
    assert table["ids"] == order
    assert [e["id"] for e in table["runs"]] == order
    by_key = {row["key"]: row for row in table["rows"]}
    for k, run_id in enumerate(order):
        spec = SPECS[run_id - 1]
        want = expected_metrics(data_dir, run_id, spec)
        for key, value in want.items():
            got = by_key[key]["values"][k]
            # Same definitions, independent code: only float rounding may differ.
            assert got == pytest.approx(value, rel=1e-9, abs=1e-12), (run_id, key)
        entry = table["runs"][k]
        assert entry["metrics"]["settled"] is True
        assert entry["controller"] == "joint_pd"
        assert entry["gains"] == {"kp": spec.kp, "kd": spec.kd}
        assert entry["reference"]["amplitude"] == spec.amplitude
        assert entry["rig"]["name"] == "paper rig" and entry["rig"]["backend"] == "sim"
        assert entry["label"] == f"run {run_id}: joint_pd kp={spec.kp:.4g} kd={spec.kd:.4g}"
    # The stiffer loops rise faster: a sanity check that the runs really differ.
    rise = dict(zip(order, by_key["rise_time_s"]["values"], strict=True))
    assert rise[3] < rise[2] < rise[1]
    assert by_key["overshoot_pct"]["unit"] == "%" and by_key["peak_torque_nm"]["unit"] == "N m"
    # Run 1's live gain change is listed with its time.
    changes = table["runs"][1]["gain_changes"]
    meta = json.loads((data_dir / "run-000001" / "samples.csv").with_name("meta.json").read_text())
    assert len(changes) == 1 and changes[0]["gains"]["kp"] == 3.0
    assert changes[0]["t_s"] == pytest.approx(0.5, abs=1e-9)  # row 500 at 1 kHz
    assert meta["events"][0]["kind"] == "gains"
    assert table["rig_differences"] == {}  # same rig in all three
    # Repeated ids count once (7 ids, 3 runs).
    again = app_client.get("/api/runs/compare", params={"ids": "1,2,3,1,2,3,1"})
    assert again.status_code == 200 and again.json()["ids"] == [1, 2, 3]


def test_unsettled_and_stepless_runs_say_so(tmp_path: Path) -> None:
    """A lightly damped stiff loop still rings at the end: no settling time. A sine run has
    no step metrics at all; the rig parameter that differs is named."""
    from server.run_compare import compare_runs
    from server.run_data import open_run

    rec = make_recorder(tmp_path)
    a = record_run(rec, RunSpec(kp=8.0, kd=0.5))
    b = record_run(rec, RunSpec(kp=2.0, kd=0.7))
    meta_path = tmp_path / f"run-{b:06d}" / "meta.json"
    meta = json.loads(meta_path.read_text())
    meta["reference"] = {"kind": "sine", "amplitude": 0.1, "frequency_hz": 0.5}
    meta["model"]["params"]["payload_mass"] = 0.05
    meta_path.write_text(json.dumps(meta))
    table = compare_runs([open_run(tmp_path / f"run-{i:06d}") for i in (a, b)])
    rows = {r["key"]: r["values"] for r in table["rows"]}
    assert rows["rise_time_s"][0] is not None and math.isfinite(rows["rise_time_s"][0])
    assert rows["settling_time_s"][0] is None and table["runs"][0]["metrics"]["settled"] is False
    assert rows["overshoot_pct"][0] > 30  # ζ small: a large overshoot
    assert rows["rise_time_s"][1] is None and rows["overshoot_pct"][1] is None
    assert rows["peak_torque_nm"][1] is not None
    assert table["rig_differences"] == {"params.payload_mass": [0.0, 0.05]}


@pytest.mark.parametrize(
    ("ids", "status", "needle"),
    [
        ("1", 422, "2-6"),
        ("1,2,3,4,5,6,7", 422, "2-6"),
        ("1,42", 404, "no run 42"),
        ("1;2", 422, "ids"),
        ("-1,2", 422, "ids"),
    ],
)
def test_compare_refuses_bad_ids(
    app_client: httpx.Client, ids: str, status: int, needle: str
) -> None:
    r = app_client.get("/api/runs/compare", params={"ids": ids})
    assert r.status_code == status, r.text
    body = r.json()
    assert body["field"] == "ids" and needle in body["message"], body
