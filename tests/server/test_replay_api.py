"""Replay API on a real server: the lecturer's show-to-everyone and a viewer's own 3D view.

The runs are written into the server's data directory before it starts (the recorder's own
files: ``recorded_runs``), so their rows are known here from the CSV alone. What the shared 3D
scene draws (``GET /api/viz``) is compared with the CSV's row at the replay time.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from devkit.live_server import LECTURER_TOKEN, start_server, wait_for
from tests.server.recorded_runs import RunSpec, write_runs

LECTURER = {"Authorization": f"Bearer {LECTURER_TOKEN}"}
STUDENT = {"Authorization": "Bearer not-the-lecturer"}
TAG = "0123456789abcdef0123456789abcdef"  # a well-formed view tag no page has


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[httpx.Client, Path]]:
    data = tmp_path_factory.mktemp("replay")
    write_runs(data, [RunSpec(kp=2.0, kd=0.5, duration=3.0, gain_change_at=1500)])
    server = start_server(data)
    try:
        with httpx.Client(base_url=server.url, timeout=10.0) as client:
            yield client, data
    finally:
        assert server.stop() == 0, server.tail()


def csv_rows(data: Path, run_id: int) -> tuple[list[str], list[list[float]]]:
    """The run's CSV read with the csv module: names (units stripped) and float rows."""
    with open(data / f"run-{run_id:06d}" / "samples.csv", newline="") as f:
        reader = csv.reader(f)
        names = [c.split(" [")[0].strip() for c in next(reader)]
        rows = []
        for r in reader:
            try:
                rows.append([float(x) for x in r])
            except ValueError:  # a units row
                continue
    return names, rows


def row_at(names: list[str], rows: list[list[float]], t_s: float) -> dict[str, float]:
    """The last row at or before t_s (seconds from the first row)."""
    it = names.index("t")
    t0 = rows[0][it]
    best = rows[0]
    for r in rows:
        if r[it] - t0 <= t_s + 1e-9:
            best = r
        else:
            break
    return dict(zip(names, best, strict=True))


def error_field(r: httpx.Response) -> str | None:
    body = r.json()
    return body.get("field") if isinstance(body, dict) else None


def test_no_replay_at_start(served: tuple[httpx.Client, Path]) -> None:
    client, _ = served
    r = client.get("/api/replay")
    assert r.status_code == 200
    assert r.json()["active"] is False


def test_refusals(served: tuple[httpx.Client, Path]) -> None:
    client, _ = served
    assert client.post("/api/replay", json={"run_id": 1}).status_code == 401
    r = client.post("/api/replay", json={"run_id": 1}, headers=STUDENT)
    assert r.status_code == 403, r.text
    r = client.post("/api/replay", json={"run_id": 99}, headers=LECTURER)
    assert (r.status_code, error_field(r)) == (404, "run_id"), r.text
    for body, field in [
        ({"run_id": 1, "t_s": 50.0}, "t_s"),  # past the run's 3 s
        ({"run_id": 1, "t_s": -1.0}, "t_s"),
        ({"run_id": 1, "speed": 0.0}, "speed"),
        ({"run_id": 1, "speed": 100.0}, "speed"),
        ({"run_id": "one"}, "run_id"),
        ({"run_id": 1, "playing": "maybe"}, "playing"),
        ({"run_id": 1, "extra": 1}, "extra"),
    ]:
        r = client.post("/api/replay", json=body, headers=LECTURER)
        assert r.status_code == 422, (body, r.text)
        assert field in (error_field(r) or ""), (body, r.text)
    r = client.post(
        "/api/replay",
        content=b'{"run_id": 1, "t_s": NaN}',
        headers={**LECTURER, "content-type": "application/json"},
    )
    assert r.status_code == 422 and "t_s" in (error_field(r) or ""), r.text
    # Nothing shown: PUT has nothing to change; a student may not end anything either.
    r = client.put("/api/replay", json={"playing": False}, headers=LECTURER)
    assert r.status_code == 409, r.text
    assert client.delete("/api/replay", headers=STUDENT).status_code == 403
    assert client.get("/api/replay").json()["active"] is False


def test_view_refusals(served: tuple[httpx.Client, Path]) -> None:
    client, _ = served
    # No viewer has this tag yet: the clock is kept for when its 3D view connects, and the
    # answer says it is not connected; there is nothing to read for it.
    r = client.put(f"/api/viz/views/{TAG}", json={"run_id": 1, "t_s": 0.5})
    assert r.status_code == 200 and r.json()["connected"] is False, r.text
    assert r.json()["t_s"] == pytest.approx(0.5)
    assert client.delete(f"/api/viz/views/{TAG}").status_code == 204
    r = client.put(f"/api/viz/views/{TAG}", json={"run_id": 99})
    assert (r.status_code, error_field(r)) == (404, "run_id"), r.text
    r = client.put("/api/viz/views/short", json={"run_id": 1})
    assert r.status_code == 422 and "view" in (error_field(r) or ""), r.text
    r = client.put(f"/api/viz/views/{TAG}", json={"run_id": 1, "live": True})
    assert r.status_code == 422, r.text  # one source only
    r = client.put(
        f"/api/viz/views/{TAG}",
        content=b'{"run_id": 1, "t_s": Infinity}',
        headers={"content-type": "application/json"},
    )
    assert r.status_code == 422 and "t_s" in (error_field(r) or ""), r.text
    assert client.get(f"/api/viz/views/{TAG}").status_code == 404


def test_run_info(served: tuple[httpx.Client, Path]) -> None:
    client, data = served
    names, rows = csv_rows(data, 1)
    it = names.index("t")
    info = client.get("/api/replay/runs/1").json()
    assert info["n_rows"] == len(rows)
    assert info["duration_s"] == pytest.approx(rows[-1][it] - rows[0][it], abs=1e-9)
    gains = [e for e in info["events"] if e["kind"] == "gains"]
    # Recorded at row 1500 (seq = start_seq + 1500): 1.5 s from the first row at 1 kHz.
    assert len(gains) == 1 and gains[0]["t_s"] == pytest.approx(
        rows[1500][it] - rows[0][it], abs=1e-9
    )
    assert "kp=4" in gains[0]["label"]
    assert client.get("/api/replay/runs/99").status_code == 404


def test_show_to_everyone(served: tuple[httpx.Client, Path]) -> None:
    client, data = served
    names, rows = csv_rows(data, 1)
    r = client.post("/api/replay", json={"run_id": 1, "speed": 4.0}, headers=LECTURER)
    assert r.status_code == 200, r.text
    st = r.json()
    assert (st["active"], st["run_id"], st["playing"], st["speed"]) == (True, 1, True, 4.0)
    # It plays: the time reported advances (at 4x the 3 s run ends within ~0.75 s).
    wait_for(lambda: client.get("/api/replay").json()["t_now_s"] > 0.5, 10, "replay advancing")
    # Pause at 1.2 s: the shared 3D scene draws the CSV's row at 1.2 s.
    r = client.put("/api/replay", json={"playing": False, "t_s": 1.2}, headers=LECTURER)
    assert r.status_code == 200, r.text
    st = r.json()
    assert st["playing"] is False and st["t_now_s"] == pytest.approx(1.2)
    want = row_at(names, rows, 1.2)
    t_rel = want["t"] - rows[0][names.index("t")]
    viz = wait_for(
        lambda: (v := client.get("/api/viz").json()) and abs(v["t"] - t_rel) < 1e-9 and v,
        10,
        "the 3D scene showing the replay row",
    )
    # Same row, so the same numbers (the CSV's shortest-repr floats round-trip exactly).
    assert viz["hub_angle"] == pytest.approx(want["hub_angle"], abs=1e-12)
    assert viz["reference"] == pytest.approx(want["reference"], abs=1e-12)
    model = client.get("/api/viz/model").json()
    arm = model["params"]["hub_radius"] + model["params"]["beam_length"]
    th, w = want["hub_angle"], want["tip_deflection"] * viz["exaggeration"]
    tip = (math.cos(th) * arm - math.sin(th) * w, math.sin(th) * arm + math.cos(th) * w)
    # Tip from the CSV's hub angle and tip deflection; the scene computes it from q_i and the
    # mode shapes' φ_i(L) (the recorder's tip_deflection is the same sum): 1e-7 m allows the
    # rounding of two float64 sums, and is 1000x below the 0.1 mm a row's step moves it here.
    assert abs(viz["tip"][0] - tip[0]) < 1e-7 and abs(viz["tip"][1] - tip[1]) < 1e-7, (
        viz["tip"],
        tip,
    )
    # A student may not move it; bad values name their field.
    assert client.put("/api/replay", json={"t_s": 0.1}, headers=STUDENT).status_code == 403
    r = client.put("/api/replay", json={"t_s": 9.0}, headers=LECTURER)
    assert (r.status_code, error_field(r)) == (422, "t_s"), r.text
    r = client.put("/api/replay", json={"speed": -1}, headers=LECTURER)
    assert r.status_code == 422 and "speed" in (error_field(r) or ""), r.text
    # End: back to live (the rig at rest at 0 rad, not the replay's hub angle).
    assert abs(want["hub_angle"]) > 0.05  # the check below can fail
    r = client.delete("/api/replay", headers=LECTURER)
    assert r.status_code == 200 and r.json()["active"] is False
    assert client.get("/api/replay").json()["active"] is False
    wait_for(lambda: abs(client.get("/api/viz").json()["hub_angle"]) < 0.01, 10, "live again in 3D")
