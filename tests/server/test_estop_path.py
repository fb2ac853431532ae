"""The rig core's own E-STOP path (controlcore.estop_listener), against a real server.

On the suite's shared server: these tests stop (SIGSTOP) and kill its loop process (one Reset
brings a new one) and freeze the web process itself (resumed in a ``finally``). Expected
values come from the protocol, not the code: an applied press names the ring row the loop
wrote in ESTOP with zero torque, and that row is the recorded run's last one (a run's
recording ends with the first row that is not RUNNING).
"""

from __future__ import annotations

import os
import signal
from collections.abc import Iterator

import httpx
import pytest
from server_harness import LECTURER_TOKEN, LiveServer, wait_for, wait_run_closed

from server.client import LabClient

ESTOP_MODE = 3.0  # controlcore.signals.Mode.ESTOP as the ring stores it
# A deadline, not a timing claim: before this work a stalled loop made each health request
# wait ~1 s (a status call on the loop's pipe); answered from shared memory it takes < 1 ms.
HEALTH_DEADLINE_S = 0.5


@pytest.fixture
def server(live: LiveServer) -> LiveServer:
    """The suite's shared server (conftest): one server fewer holding a loop CPU. Every test
    here leaves it as found — running loop, IDLE, web process running."""
    return live


@pytest.fixture
def op(server: LiveServer) -> Iterator[httpx.Client]:
    """The lecturer (may operate at any time), from IDLE with a reference that needs torque."""
    headers = {"Authorization": f"Bearer {LECTURER_TOKEN}"}
    with httpx.Client(base_url=server.url, timeout=15.0, headers=headers) as client:
        client.post("/api/stop")
        client.post("/api/reset")
        wait_for(lambda: client.get("/api/health").json()["mode"] == "IDLE", 30, "IDLE")
        r = client.put("/api/reference", json={"kind": "step", "amplitude": 0.3})
        assert r.status_code == 200, r.text
        yield client
        client.post("/api/stop")
        client.post("/api/reset")


def estop_url(client: httpx.Client) -> str:
    url = client.get("/api/health").json()["estop"]["http"]
    assert url.startswith("http://127.0.0.1:") and url.endswith("/estop"), url
    return url


def start_run(op: httpx.Client, duration_s: float = 30.0) -> int:
    r = op.post("/api/run", json={"duration_s": duration_s, "home": False})
    assert r.status_code == 200, r.text
    run_id = r.json()["run_id"]
    # Running long enough for the step to need torque (the controller answers within ms).
    wait_for(lambda: torque_while_running(op), 10, "torque while running")
    return run_id


def torque_while_running(client: httpx.Client) -> bool:
    """The run needs torque now; an unprovoked end of the run (a FAULT) fails the test here."""
    state = client.get("/api/state").json()
    assert state["mode"] == "RUNNING", (state["mode"], state["reason"])
    return abs(state["sample"]["torque"]) > 1e-3


def last_row(op: httpx.Client, run_id: int) -> tuple[list[str], list[float]]:
    text = op.get(f"/api/runs/{run_id}/data.csv").text
    lines = [line for line in text.splitlines() if line]
    names = [c.split(" [")[0].strip() for c in lines[0].split(",")]
    return names, [float(v) for v in lines[-1].split(",")]


def loop_pid(url: str) -> int:
    pid = httpx.get(url, timeout=2.0).json()["loop_pid"]
    assert isinstance(pid, int) and pid > 0
    return pid


def test_health_names_the_path_and_a_press_stops_a_run(op: httpx.Client) -> None:
    url = estop_url(op)
    run_id = start_run(op)
    r = httpx.post(url, timeout=2.0)  # no token, no body
    assert r.status_code == 200, r.text
    press = r.json()
    assert press["mode"] == "ESTOP" and press["applied"] is True, press
    # The loop's own record: applied after it was received, on this machine's monotonic clock.
    assert press["applied_at_s"] >= press["received_at_s"]
    state = op.get("/api/state").json()
    assert state["mode"] == "ESTOP" and state["reason"] == "emergency stop", state
    meta = wait_run_closed(op, run_id)
    assert meta["status"] == "estopped", meta
    names, row = last_row(op, run_id)
    assert row[names.index("mode")] == ESTOP_MODE
    assert row[names.index("torque")] == 0.0  # exactly: the supervisor writes 0.0, not a value


def test_cross_origin_preflight_and_press(server: LiveServer, op: httpx.Client) -> None:
    url = estop_url(op)
    origin = "http://console.example:8080"
    pre = httpx.options(
        url,
        headers={"Origin": origin, "Access-Control-Request-Method": "POST"},
        timeout=2.0,
    )
    assert pre.status_code == 204
    assert pre.headers["access-control-allow-origin"] == origin
    assert "POST" in pre.headers["access-control-allow-methods"]
    r = httpx.post(url, headers={"Origin": origin}, timeout=2.0)
    assert r.status_code == 200 and r.headers["access-control-allow-origin"] == origin


def test_bad_requests_are_refused_with_an_error_body(op: httpx.Client) -> None:
    url = estop_url(op)
    before = httpx.get(url, timeout=2.0).json()
    base = url.removesuffix("/estop")
    r = httpx.post(base + "/nowhere", timeout=2.0)
    assert r.status_code == 404 and r.json()["code"] == "not_found"
    r = httpx.put(url, timeout=2.0)
    assert r.status_code == 405 and set(r.json()) == {"code", "message", "field"}
    r = httpx.post(url, content=b"x" * 5000, timeout=2.0)  # a body beyond the 4 KiB cap
    assert r.status_code == 400 and r.json()["code"] == "invalid"
    # Nothing of that pressed: the press count is unchanged and the loop still IDLE.
    after = httpx.get(url, timeout=2.0).json()
    assert after["presses"] == before["presses"] and after["mode"] == "IDLE", (before, after)
    assert op.get("/api/state").json()["mode"] == "IDLE"


def test_press_works_while_the_web_tier_is_frozen(server: LiveServer, op: httpx.Client) -> None:
    # From IDLE (E-STOP is accepted in any mode): what is shown is the path, not the run's
    # record, which test_health_names_the_path_and_a_press_stops_a_run covers.
    url = estop_url(op)
    os.kill(server.proc.pid, signal.SIGSTOP)
    try:
        # The rig core's health, from the listener: the loop runs on without the web tier.
        rig = httpx.get(url, timeout=2.0).json()
        r = httpx.post(url, timeout=2.0)  # the web process cannot answer anything now
    finally:
        os.kill(server.proc.pid, signal.SIGCONT)
    assert rig["status"] == "ok" and rig["mode"] == "IDLE", rig
    assert r.status_code == 200 and r.json()["applied"] is True, r.text
    state = op.get("/api/state").json()
    assert state["mode"] == "ESTOP" and state["reason"] == "emergency stop", state


def test_stalled_loop_health_says_stalled_and_estop_kills_it(
    server: LiveServer, op: httpx.Client
) -> None:
    url = estop_url(op)
    run_id = start_run(op)
    pid = loop_pid(url)
    os.kill(pid, signal.SIGSTOP)
    try:
        # The stall is seen once no cycle ran for 0.1 s (controlcore.loop_process.STALL_AFTER_S).
        def stalled() -> dict | None:
            health = httpx.get(server.url + "/api/health", timeout=HEALTH_DEADLINE_S).json()
            return health if health["status"] == "stalled" else None

        health = wait_for(stalled, 5, "health says stalled")
        assert health["loop_alive"] is True and health["loop_cycle_age_s"] > 0.1
        assert health["mode"] == "RUNNING"  # the newest row's mode, as last published
        rig = httpx.get(url, timeout=2.0).json()  # the listener's view agrees
        assert rig["status"] == "stalled" and rig["mode"] == "RUNNING", rig
        # The API's E-STOP: the latch is pressed, the loop cannot apply it, so after 0.5 s its
        # process is killed; that kill is the e-stop, and is recorded as one.
        r = op.post("/api/estop")
    finally:
        try:
            os.kill(pid, signal.SIGCONT)
        except ProcessLookupError:
            pass
    assert r.status_code == 200 and r.json()["mode"] == "ESTOP", r.text
    state = op.get("/api/state").json()
    assert state["loop_alive"] is False and state["mode"] == "ESTOP", state
    assert state["reason"].startswith("emergency stop: the loop did not apply it"), state
    meta = wait_run_closed(op, run_id)
    assert meta["status"] == "estopped", meta
    # One Reset reaches IDLE (the press that forced the kill does not e-stop the new loop).
    r = op.post("/api/reset")
    assert r.status_code == 200 and r.json()["mode"] == "IDLE", r.text
    assert op.get("/api/health").json()["status"] == "ok"


def test_stalled_loop_direct_press_kills_it_and_one_reset_recovers(
    server: LiveServer, op: httpx.Client
) -> None:
    url = estop_url(op)
    run_id = start_run(op)
    pid = loop_pid(url)
    os.kill(pid, signal.SIGSTOP)
    try:
        r = httpx.post(url, timeout=3.0)
    finally:
        try:
            os.kill(pid, signal.SIGCONT)
        except ProcessLookupError:
            pass
    press = r.json()
    assert press["applied"] is False and press["killed"] is True, press
    # The web tier learns of the death from the loop's lifeline; it names the e-stop.
    state = wait_for(
        lambda: (s := op.get("/api/state").json())["loop_alive"] is False and s, 10, "loop down"
    )
    assert state["mode"] == "ESTOP" and "emergency stop" in state["reason"], state
    assert wait_run_closed(op, run_id)["status"] == "estopped"
    assert op.post("/api/reset").json()["mode"] == "IDLE"
    new_pid = loop_pid(url)
    assert new_pid != pid
    # The listener serves the new loop: a press is applied again.
    start_run(op)
    assert httpx.post(url, timeout=2.0).json()["applied"] is True


def test_client_estop_uses_the_listener_and_survives_a_frozen_web_tier(
    server: LiveServer, op: httpx.Client
) -> None:
    with LabClient(server.url, timeout=1.0) as client:  # a viewer's client: no token
        first = client.estop_direct()  # learns the URL from health, then presses
        assert first["applied"] is True and first["mode"] == "ESTOP", first
        os.kill(server.proc.pid, signal.SIGSTOP)
        try:
            # The API cannot answer within the client's 1 s; the listener's answer stands.
            out = client.estop()
        finally:
            os.kill(server.proc.pid, signal.SIGCONT)
    assert out.mode == "ESTOP" and "listener" in out.reason, out
    assert op.get("/api/state").json()["mode"] == "ESTOP"
