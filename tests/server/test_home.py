"""Home and recovery against a real server (issue 12 item 6): POST /api/home, POST /api/reset
{"rig": true}, POST /api/run homing first by default.

One server of its own (real uvicorn, real loop process, real sim rig with its 1 ms delay), the
harness's lenient loop limits (and a 2 s stall limit: 0.3 s stalls were seen on this shared
machine). The controller is default strain feedback (settles a 1.57 rad step in about 1.0 s on
this rig, issue 12 item 3), so a 3 s run holds the whole step.

Time base of the metrics compared: the sim rig advances one period per executed cycle
(lockstep), while a row's ``t`` is the loop's deadline clock, which jumps over skipped
deadlines on a loaded machine. So the step metrics are computed here on the plant's time
(row index × period) from the recorded CSV; the server's own metrics must agree as well when
neither run skipped a cycle.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from server_harness import LiveServer, start_server, wait_run_closed

from controlcore.analysis import step_metrics

STEP = {"kind": "step", "amplitude": 1.57}


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    live = start_server(
        tmp_path_factory.mktemp("home"),
        lease_ttl_s="600",
        viser="false",
    )
    yield live
    assert live.stop() == 0, live.tail()


@pytest.fixture(scope="module")
def op(server: LiveServer) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server.url, timeout=60.0) as client:
        r = client.post("/api/lease", json={"name": "home test"})
        assert r.status_code == 200, r.text
        client.headers["Authorization"] = f"Bearer {r.json()['token']}"
        yield client


def _step_run(client: httpx.Client, server: LiveServer, **body: object) -> dict:
    r = client.post("/api/run", json={"duration_s": 3.0, **body})
    assert r.status_code == 200, r.text
    meta = wait_run_closed(client, r.json()["run_id"], timeout=30.0)
    assert meta["end_reason"] == "run complete", (meta["end_reason"], server.tail())
    return meta


def _plant_time_metrics(client: httpx.Client, meta: dict) -> dict:
    """Step metrics of the tip angle on the plant's clock (one period per recorded row)."""
    text = client.get(f"/api/runs/{meta['id']}/data.csv").text
    header, _, body = text.partition("\n")
    names = [h.split(" [")[0] for h in header.split(",")]
    data = np.array([[float(v) for v in line.split(",")] for line in body.splitlines() if line])
    running = data[:, names.index("mode")] == 1
    tip = data[running, names.index("tip_angle")]
    t = np.arange(tip.size) / meta["rate_hz"]
    return step_metrics(t, tip, 1.57, initial=0.0).to_dict()


def _hub_angle(client: httpx.Client) -> float:
    return client.get("/api/state").json()["sample"]["hub_angle"]


def test_repeated_steps_give_the_same_metrics_when_each_run_homes_first(
    server: LiveServer, op: httpx.Client
) -> None:
    assert op.put("/api/controller", json={"name": "strain_feedback"}).status_code == 200
    assert op.put("/api/reference", json=STEP).status_code == 200
    runs = [_step_run(op, server), _step_run(op, server)]  # the second homes from 1.57 rad
    first, second = (_plant_time_metrics(op, meta) for meta in runs)
    # Same start (rest at 0, within an encoder count) → same response: 2 % of the figure;
    # the overshoot (a few %) also within 0.1 percentage point (one 1 ms sample of noise).
    assert 0.5 < first["settling_time"] < 1.5, first  # the step really moved the arm
    assert second["settling_time"] == pytest.approx(first["settling_time"], rel=0.02)
    assert second["overshoot"] == pytest.approx(first["overshoot"], rel=0.02, abs=0.1)
    if all(meta["cycles_skipped"] == 0 for meta in runs):  # then loop time = plant time
        served = [meta["metrics"]["step_tip_angle"] for meta in runs]
        assert served[1]["settling_time"] == pytest.approx(served[0]["settling_time"], rel=0.02)
    # Without homing the third run starts at 1.57 rad already: nothing like a step from 0.
    third = _step_run(op, server, home=False)
    assert third["metrics"].get("step_tip_angle") != runs[0]["metrics"]["step_tip_angle"]
    start = _plant_time_metrics(op, third)
    assert start["settling_time"] != pytest.approx(first["settling_time"], rel=0.2), start


def test_a_fault_mid_move_then_reset_and_home_gets_back_to_idle_at_zero(
    server: LiveServer, op: httpx.Client
) -> None:
    assert op.put("/api/reference", json=STEP).status_code == 200
    assert op.post("/api/run", json={"home": True}).status_code == 200
    deadline = time.monotonic() + 10.0
    while _hub_angle(op) < 0.5:  # mid-move
        assert time.monotonic() < deadline, server.tail()
        time.sleep(0.01)
    assert op.post("/api/estop").json()["mode"] == "ESTOP"
    r = op.post("/api/home")
    assert r.status_code == 409 and "reset first" in r.json()["message"], r.text
    assert op.post("/api/reset").json()["mode"] == "IDLE"
    r = op.post("/api/home")
    assert r.status_code == 200, r.text
    body = r.json()
    assert (body["mode"], body["reason"]) == ("IDLE", "homed")
    assert body["homing"]["from_rad"] > 0.5 and body["homing"]["torque_limit_nm"] == 1.0
    assert abs(body["hub_angle_rad"]) < 2e-3
    assert abs(_hub_angle(op)) < 2e-3 + 2e-3  # IDLE: the arm may creep by a count or so
    state = op.get("/api/state").json()
    assert [t["reason"] for t in state["transitions"]][-2:] == ["homing", "homed"]


def test_reset_rig_home_while_running_and_the_openapi_bodies(
    server: LiveServer, op: httpx.Client
) -> None:
    assert op.put("/api/reference", json={"kind": "step", "amplitude": 0.3}).status_code == 200
    assert op.post("/api/run", json={"home": False}).status_code == 200
    r = op.post("/api/home")
    assert r.status_code == 409 and r.json()["code"] == "conflict", r.text
    r = op.post("/api/reset", json={"rig": True})
    assert r.status_code == 409, r.text  # still running
    op.post("/api/stop")
    r = op.post("/api/reset", json={"rig": True})
    assert r.status_code == 200 and r.json()["mode"] == "IDLE", r.text
    deadline = time.monotonic() + 5.0
    while abs(_hub_angle(op)) > 0.0:  # the rebuilt rig's first samples arrive
        assert time.monotonic() < deadline
        time.sleep(0.01)
    r = op.post("/api/reset", json={"rig": "maybe"})
    assert r.status_code == 422 and "rig" in r.text, r.text
    assert op.post("/api/reset").status_code == 200  # no body: as before
    assert httpx.post(server.url + "/api/home").status_code == 401  # operator only
    spec = op.get("/openapi.json").json()
    assert "/api/home" in spec["paths"]
    schemas = spec["components"]["schemas"]
    assert "rig" in schemas["ResetRequest"]["properties"]
    assert schemas["RunRequest"]["properties"]["home"]["default"] is True
    assert Path(server.data_dir).is_dir()
