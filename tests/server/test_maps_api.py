"""``/api/maps`` over a real uvicorn: job, progress, result, figure, exports, bounds, cancel.

Expected values come from outside the server: the spectral radius of a point from
``controlcore.margins.margins`` on the same rig, the PNG decoded by matplotlib, the exports
read back by numpy and csv.
"""

from __future__ import annotations

import csv
import io
import time

import httpx
import numpy as np
import pytest
from matplotlib.image import imread
from server_harness import LiveServer

from controlcore.controllers.choice import ControllerChoice
from controlcore.loop import design_model
from controlcore.margins import margins
from controlcore.simrig import SimRigConfig
from server.client import LabClient

# joint PD on the shipped rig (1 ms delay): kd 0.01 is unstable, larger kd stable, so the map
# crosses the stability boundary
SMALL = {
    "controller": {"name": "joint_pd"},
    "duration_s": 1.0,
    "x": {"gain": "kp", "lo": 0.5, "hi": 6.0, "n": 6},
    "y": {"gain": "kd", "lo": 0.01, "hi": 1.0, "n": 5},
}


def _wait_done(http: httpx.Client, job_id: str, timeout: float = 120.0) -> dict:
    deadline = time.monotonic() + timeout
    seen = []
    while time.monotonic() < deadline:
        job = http.get(f"/api/maps/{job_id}").json()
        seen.append(job["progress"])
        if job["status"] not in ("queued", "running"):
            job["seen"] = seen
            return job
        time.sleep(0.1)  # polling interval, bounded by the deadline
    raise AssertionError(f"map {job_id} not finished within {timeout} s: {job}")


@pytest.fixture(scope="module")
def done(live: LiveServer) -> dict:
    with httpx.Client(base_url=live.url, timeout=30.0) as http:
        r = http.post("/api/maps", json=SMALL, headers={"X-Client-Id": "fixture"})
        assert r.status_code == 202, r.text
        job = r.json()
        assert job["status"] in ("queued", "running") and len(job["id"]) == 12
        return _wait_done(http, job["id"])


def test_job_reports_progress_then_the_map(done: dict) -> None:
    assert done["status"] == "done", done
    assert done["seen"] == sorted(done["seen"]) and done["progress"] == 1.0
    res = done["result"]
    assert res["x"]["values"] == pytest.approx(np.linspace(0.5, 6.0, 6).tolist())
    assert res["y"]["values"] == pytest.approx(np.linspace(0.01, 1.0, 5).tolist())
    rho = np.array(res["metrics"]["spectral_radius"], dtype=float)
    assert rho.shape == (5, 6)
    # the corner points against margins() on the same (default sim) rig
    rig = SimRigConfig().build(1000.0, "virtual")
    rig.configure()
    design = design_model(rig)
    for iy, ix in ((0, 0), (4, 5), (2, 3)):
        gains = {"kp": res["x"]["values"][ix], "kd": res["y"]["values"][iy]}
        ctrl = ControllerChoice(name="joint_pd", gains=gains).build(design, 1e-3, delay_s=1e-3)
        m = margins(rig.model, ctrl, 1000.0, 1e-3)
        assert rho[iy, ix] == pytest.approx(m.spectral_radius, rel=1e-12)
        assert res["stable"][iy][ix] == m.stable
    rig.close()
    stable = np.array(res["stable"])
    assert stable.any() and not stable.all()  # the map crosses the boundary
    assert set(res["metrics"]) >= {"settling_time_s", "overshoot_pct", "peak_tip_deflection_m",
                                   "torque_rms_nm", "saturation_fraction", "delay_margin_s"}


def test_png_draws_the_map_and_its_boundary(live: LiveServer, done: dict) -> None:
    r = httpx.get(f"{live.url}/api/maps/{done['id']}.png?metric=torque_rms_nm", timeout=30)
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    img = imread(io.BytesIO(r.content), format="png")
    assert img.shape[0] == 520 and img.shape[1] == 700  # 7 x 5.2 in at 100 dpi
    rgb = img[..., :3]
    red = (rgb[..., 0] > 0.9) & (rgb[..., 1] < 0.15) & (rgb[..., 2] < 0.15)
    assert red.sum() > 50  # the |λ| = 1 contour
    bad = httpx.get(f"{live.url}/api/maps/{done['id']}.png?metric=nope", timeout=30)
    assert bad.status_code == 422 and bad.json()["field"] == "metric"


def test_csv_and_npz_hold_the_same_numbers(live: LiveServer, done: dict) -> None:
    res = done["result"]
    r = httpx.get(f"{live.url}/api/maps/{done['id']}.csv", timeout=30)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    rows = list(csv.DictReader(io.StringIO(r.text)))
    assert len(rows) == 30
    k = 2 * 6 + 3  # iy = 2, ix = 3 (rows run over x within each y)
    assert float(rows[k]["kp"]) == pytest.approx(res["x"]["values"][3])
    assert float(rows[k]["kd"]) == pytest.approx(res["y"]["values"][2])
    assert float(rows[k]["spectral_radius"]) == pytest.approx(
        res["metrics"]["spectral_radius"][2][3], rel=1e-15
    )
    z = httpx.get(f"{live.url}/api/maps/{done['id']}.npz", timeout=30)
    data = np.load(io.BytesIO(z.content))
    np.testing.assert_allclose(data["spectral_radius"], res["metrics"]["spectral_radius"],
                               rtol=1e-15)  # fmt: skip
    assert data["stable"].tolist() == res["stable"]


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"x": {"gain": "kq", "lo": 0.5, "hi": 6.0, "n": 6}}, "x.gain"),
        ({"x": {"gain": "kp", "lo": 0.5, "hi": 6.0, "n": 129}}, "x.n"),
        ({"y": {"gain": "kd", "lo": 1.0, "hi": 0.5, "n": 4}}, "y.hi"),
        ({"y": {"gain": "kd", "lo": 0.0, "hi": 200.0, "n": 4}}, "y.hi"),  # kd ≤ 100
        ({"y": {"gain": "kp", "lo": 0.5, "hi": 2.0, "n": 4}}, "y.gain"),
        ({"controller": {"name": "nope"}}, "controller.name"),
        ({"controller": {"name": "passivity_pid"},
          "x": {"gain": "kp", "lo": 1, "hi": 2, "n": 3},
          "y": {"gain": "ki", "lo": 0.01, "hi": 0.1, "n": 3}}, "controller.name"),
        ({"duration_s": 60.0}, "duration_s"),
        ({"duration_s": 10.0, "x": {"gain": "kp", "lo": 0.5, "hi": 6.0, "n": 128},
          "y": {"gain": "kd", "lo": 0.01, "hi": 1.0, "n": 128}}, "duration_s"),  # work bound
    ],
)  # fmt: skip
def test_bad_input_names_the_field(live: LiveServer, change: dict, field: str) -> None:
    r = httpx.post(f"{live.url}/api/maps", json={**SMALL, **change},
                   headers={"X-Client-Id": f"bad-{field}"}, timeout=30)  # fmt: skip
    assert 400 <= r.status_code < 500, r.text
    body = r.json()
    assert body["field"] == field, body
    assert body["code"] and body["message"]


def test_one_job_per_client_and_cancel(live: LiveServer) -> None:
    big = {**SMALL, "duration_s": 3.0,
           "x": {"gain": "kp", "lo": 0.5, "hi": 6.0, "n": 128},
           "y": {"gain": "kd", "lo": 0.01, "hi": 1.0, "n": 128}}  # fmt: skip
    with httpx.Client(base_url=live.url, timeout=30.0) as http:
        first = http.post("/api/maps", json=big, headers={"X-Client-Id": "alice"})
        assert first.status_code == 202, first.text
        job = first.json()["id"]
        again = http.post("/api/maps", json=SMALL, headers={"X-Client-Id": "alice"})
        assert again.status_code == 409 and again.json()["field"] == "id"
        assert job in again.json()["message"]
        other = http.post("/api/maps", json=SMALL, headers={"X-Client-Id": "bob"})
        assert other.status_code == 202  # another client may queue its own
        gone = http.delete(f"/api/maps/{job}")
        assert gone.status_code == 200
        assert _wait_done(http, job, timeout=30.0)["status"] == "cancelled"
        # bob's map runs after the cancelled one and completes
        assert _wait_done(http, other.json()["id"])["status"] == "done"
        # alice may start again now
        again = http.post("/api/maps", json=SMALL, headers={"X-Client-Id": "alice"})
        assert again.status_code == 202
        assert _wait_done(http, again.json()["id"])["status"] == "done"
        assert http.get("/api/maps/000000000000").status_code == 404
        assert http.get(f"/api/maps/{job}.png").status_code == 409  # cancelled: no map


def test_lab_client_gain_map(live: LiveServer) -> None:
    seen: list[float] = []
    with LabClient(live.url) as client:
        res = client.gain_map("joint_pd", ("kp", 1.0, 3.0, 3), ("kd", 0.2, 0.8, 2),
                              duration_s=0.5, progress=seen.append)  # fmt: skip
    assert len(res["metrics"]["settling_time_s"]) == 2
    assert len(res["metrics"]["settling_time_s"][0]) == 3
    assert seen and seen[-1] == 1.0 and len(res["id"]) == 12


def test_cli_writes_png_and_csv(tmp_path) -> None:
    from server.cli import main

    code = main(["map", "--controller", "joint_pd", "--x", "kp:0.5:6:4", "--y", "kd:0.05:1:3",
                 "--metric", "settling", "--duration", "0.5", "--out", str(tmp_path),
                 "--name", "m", "--quiet"])  # fmt: skip
    assert code == 0
    png = (tmp_path / "m.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    rows = list(csv.DictReader(io.StringIO((tmp_path / "m.csv").read_text())))
    assert len(rows) == 12 and float(rows[-1]["kp"]) == 6.0 and float(rows[-1]["kd"]) == 1.0
    assert main(["map", "--controller", "joint_pd", "--x", "kp:0.5:6", "--y", "kd:0:1:3",
                 "--quiet", "--out", str(tmp_path)]) == 2  # fmt: skip
    assert main(["map", "--controller", "joint_pd", "--x", "kp:0.5:6:3", "--y", "kd:0:1:3",
                 "--metric", "nope", "--quiet", "--out", str(tmp_path)]) == 2  # fmt: skip
