"""The class queue on a real server (real uvicorn on loopback, real loop process, SQLite in the
data directory) with short slots: positions, ETAs, expiry and handover, confirm time-outs,
preempt, the rejoin block, 403 for every change by a non-holder, 30 clients joining at once,
and a restart after SIGKILL.

Waiting is event-driven: ``GET /api/queue?since=<version>&wait_s=`` answers when the queue
changes. Durations measured between server-side timestamps (sessions log) are bounded below
exactly (a slot never ends early) and above by a scheduling slack for a shared 2-core machine.
"""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from server_harness import LECTURER_TOKEN, LiveServer, start_server

SLOT_S, CONFIRM_S, HANDOVER_S, TTL_S, BLOCK_S = 4.0, 4.0, 1.0, 8.0, 3.0
# [s] timer wake-up + request latency on a loaded shared machine (the server has been seen
# answering nothing for 3-4 s at a load of 14 on 2 cores, hence a TTL and a confirm time well
# above that, so the tests' own browsers never miss one).
SLACK_S = 3.0
CLASS = {
    "slot_s": str(SLOT_S),
    "confirm_s": str(CONFIRM_S),
    "handover_s": str(HANDOVER_S),
    "lease_ttl_s": str(TTL_S),
    "rejoin_block_s": str(BLOCK_S),
    "viser": "false",
    "simulate_prewarm": "false",
}
LECT = {"Authorization": f"Bearer {LECTURER_TOKEN}"}
HTTP = httpx.Client(timeout=30.0)


def start_class_server(data_dir: Path, **settings: str) -> LiveServer:
    """The real server (``flexlab serve``'s app: the queue is wired in its lifespan)."""
    return start_server(data_dir, **{**CLASS, **settings})


@pytest.fixture(scope="module")
def srv(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    server = start_class_server(tmp_path_factory.mktemp("class-data"))
    yield server
    assert server.stop() == 0, server.tail()


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def queue(url: str, token: str | None = None) -> dict[str, Any]:
    r = HTTP.get(url + "/api/queue", headers=bearer(token) if token else None)
    assert r.status_code == 200, r.text
    return r.json()


def wait_queue(
    url: str, until: Callable[[dict[str, Any]], bool], timeout: float = 30.0
) -> dict[str, Any]:
    """Long-poll the queue until ``until(snapshot)`` holds."""
    deadline = time.monotonic() + timeout
    snap = queue(url)
    while not until(snap):
        if time.monotonic() > deadline:
            raise AssertionError(f"queue never reached the state: {snap}")
        r = HTTP.get(url + "/api/queue", params={"since": snap["version"], "wait_s": 5})
        snap = r.json()
    return snap


def wait_for(check: Callable[[], bool], timeout: float = 20.0) -> None:
    """Poll a condition the server offers no notice for (a run record closing)."""
    deadline = time.monotonic() + timeout
    while not check():
        if time.monotonic() > deadline:
            raise AssertionError("condition not reached")
        time.sleep(0.05)


def join(url: str, name: str, **kw: Any) -> dict[str, Any]:
    r = HTTP.post(url + "/api/queue", json={"name": name, **kw})
    assert r.status_code == 200, r.text
    return r.json()


def holder(snap: dict[str, Any]) -> str | None:
    return snap["holder"]["name"] if snap["holder"] else None


def sessions(url: str) -> dict[str, dict[str, Any]]:
    """The sessions log by name (the latest session of each name)."""
    r = HTTP.get(url + "/api/sessions", headers=LECT)
    assert r.status_code == 200, r.text
    return {s["name"]: s for s in r.json()}


class Heartbeat:
    """A student's browser: heartbeats every TTL/6 while alive."""

    def __init__(self, url: str, token: str) -> None:
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._main, args=(url, token), daemon=True)
        self._thread.start()

    def _main(self, url: str, token: str) -> None:
        with httpx.Client(timeout=10.0) as client:
            while not self._stop.wait(TTL_S / 6):
                try:
                    r = client.post(url + "/api/lease/heartbeat", headers=bearer(token))
                except httpx.TransportError:  # the server was killed (the restart test)
                    return
                if r.status_code != 200:
                    return

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(10)


def run_status(url: str, run_id: int) -> str:
    return HTTP.get(f"{url}/api/runs/{run_id}").json()["status"]


def start_run(url: str, token: str) -> int:
    assert HTTP.post(url + "/api/reset", headers=bearer(token)).status_code == 200
    # A small step: the slot-end homing back from it is short (~1 s), so the handover times
    # below measure the queue, not a homing move from the default 1.57 rad.
    ref = {"kind": "step", "amplitude": 0.1}
    assert HTTP.put(url + "/api/reference", json=ref, headers=bearer(token)).status_code == 200
    r = HTTP.post(url + "/api/run", headers=bearer(token), json={})
    assert r.status_code == 200, r.text
    return int(r.json()["run_id"])


@pytest.fixture
def url(srv: LiveServer) -> Iterator[str]:
    """The server with an empty, running queue (every test leaves it so too)."""
    yield srv.url
    u = srv.url
    HTTP.post(u + "/api/queue/pause", headers=LECT)  # no offers while emptying it
    HTTP.put(u + "/api/maintenance", json={"on": False}, headers=LECT)
    HTTP.post(u + "/api/lease/release", headers=LECT)
    for w in queue(u)["waiting"]:
        HTTP.post(u + "/api/queue/remove", json={"name": w["name"]}, headers=LECT)
    HTTP.post(u + "/api/queue/skip", headers=LECT)
    HTTP.post(u + "/api/queue/resume", headers=LECT)
    wait_queue(u, lambda s: not s["holder"] and not s["waiting"] and not s["handover"])


def test_positions_etas_expiry_handover_and_confirm_timeout(url: str) -> None:
    a = join(url, "Ada")
    assert (a["position"], a["phase"]) == (0, "offered")  # a free rig is offered at once
    b, c = join(url, "Ben"), join(url, "Cy")
    assert (b["position"], c["position"], c["queue_size"]) == (1, 2, 2)
    # Ada still to confirm: Ben waits her full slot and a handover; Cy one more of each.
    assert b["eta_s"] == pytest.approx(SLOT_S + HANDOVER_S)
    assert c["eta_s"] == pytest.approx(2 * (SLOT_S + HANDOVER_S))
    r = HTTP.put(url + "/api/reference", json={"kind": "step", "amplitude": 0.1},
                 headers=bearer(a["token"]))  # fmt: skip
    assert r.status_code == 403 and "confirm" in r.json()["message"]
    assert HTTP.post(url + "/api/queue/confirm", headers=bearer(a["token"])).status_code == 200
    beat = Heartbeat(url, a["token"])
    try:
        run_id = start_run(url, a["token"])
        snap = queue(url, c["token"])
        assert snap["holder"]["phase"] == "active" and 0 < snap["holder"]["time_left_s"] <= SLOT_S
        assert snap["holder"]["slot_ends_at"] == pytest.approx(
            snap["now"] + snap["holder"]["time_left_s"], abs=1e-6
        )
        # The ETAs count down with Ada's time left: same formula, now from the live slot.
        left = snap["holder"]["time_left_s"]
        assert [w["eta_s"] for w in snap["waiting"]] == pytest.approx(
            [left + HANDOVER_S, left + 2 * HANDOVER_S + SLOT_S], abs=1e-6
        )
        assert snap["you"]["position"] == 2
        # Slot end: the run is stopped, a handover gap, then Ben is offered.
        snap = wait_queue(url, lambda s: holder(s) != "Ada")
        assert snap["holder"] is None or holder(snap) == "Ben"
        wait_for(lambda: run_status(url, run_id) != "recording")
        # The run is over; the rig may still be homing for the next student (the loop shows
        # that move as RUNNING "homing", and the handover gap starts after it).
        st = HTTP.get(url + "/api/state").json()
        assert st["mode"] != "RUNNING" or st["reason"] == "homing", st["reason"]
        snap = wait_queue(url, lambda s: holder(s) == "Ben")
    finally:
        beat.stop()
    log = sessions(url)
    ada, ben = log["Ada"], log["Ben"]
    assert ada["ended"] == "expired" and ada["confirmed"] is True
    assert SLOT_S <= ada["to"] - ada["from"] <= SLOT_S + SLACK_S
    assert [r["id"] for r in ada["runs"]] == [run_id] and ada["runs"][0]["operator"] == "Ada"
    assert HANDOVER_S <= ben["offered_at"] - ada["to"] <= HANDOVER_S + SLACK_S
    r = HTTP.put(url + "/api/reference", json={"kind": "step", "amplitude": 0.1},
                 headers=bearer(a["token"]))  # fmt: skip
    assert r.status_code == 403
    # Ben never confirms: skipped after CONFIRM_S, Cy offered with no handover gap.
    wait_queue(url, lambda s: holder(s) == "Cy")
    log = sessions(url)
    ben, cy = log["Ben"], log["Cy"]
    assert ben["ended"] == "skipped" and ben["confirmed"] is False
    assert CONFIRM_S <= ben["to"] - ben["offered_at"] <= CONFIRM_S + SLACK_S
    assert cy["offered_at"] - ben["to"] <= SLACK_S
    # Cy confirms and sends no heartbeat: the slot is lost after TTL_S.
    assert HTTP.post(url + "/api/queue/confirm", headers=bearer(c["token"])).status_code == 200
    wait_queue(url, lambda s: holder(s) != "Cy")
    cy = sessions(url)["Cy"]
    assert cy["ended"] == "expired" and "heartbeat" in cy["detail"]
    assert TTL_S <= cy["to"] - cy["from"] <= TTL_S + SLACK_S
    # Re-joining puts you at the back; leaving is "left".
    d = join(url, "Dee")
    assert join(url, "Ben")["position"] == 1 + (d["position"] > 0)
    wait_queue(url, lambda s: holder(s) == "Dee")
    HTTP.post(url + "/api/queue/confirm", headers=bearer(d["token"]))
    assert HTTP.delete(url + "/api/queue", headers=bearer(d["token"])).json()["name"] == "Dee"
    assert sessions(url)["Dee"]["ended"] == "left"


def test_preempt_release_and_the_rejoin_block(url: str) -> None:
    e = join(url, "Eve")
    HTTP.post(url + "/api/queue/confirm", headers=bearer(e["token"]))
    f = join(url, "Fay")
    beat = Heartbeat(url, e["token"])
    try:
        run_id = start_run(url, e["token"])
        r = HTTP.post(url + "/api/lease/preempt", headers=bearer(f["token"]))
        assert r.status_code == 403  # a student cannot
        r = HTTP.post(url + "/api/lease/preempt", headers=LECT)
        assert r.status_code == 200 and r.json()["released"] == "Eve"
        wait_for(lambda: run_status(url, run_id) != "recording")
        snap = queue(url, e["token"])
        assert holder(snap) == "lecturer" and snap["holder"]["role"] == "lecturer"
        assert [w["name"] for w in snap["waiting"]] == ["Eve", "Fay"]  # Eve kept the head
        assert snap["you"]["position"] == 1
        ref = {"kind": "step", "amplitude": 0.05}
        assert HTTP.put(url + "/api/reference", json=ref, headers=LECT).status_code == 200
        r = HTTP.put(url + "/api/reference", json=ref, headers=bearer(e["token"]))
        assert r.status_code == 403
    finally:
        beat.stop()
    assert HTTP.post(url + "/api/lease/release", headers=LECT).status_code == 200
    snap = wait_queue(url, lambda s: holder(s) == "Eve")
    log = sessions(url)
    assert log["lecturer"]["ended"] == "released"
    assert HANDOVER_S <= log["Eve"]["offered_at"] - log["lecturer"]["to"] <= HANDOVER_S + SLACK_S
    # Removed: blocked for BLOCK_S, by name and by token, then welcome again.
    r = HTTP.post(url + "/api/queue/remove", json={"name": "fay"}, headers=LECT)
    assert r.status_code == 200 and r.json()["name"] == "Fay"
    r = HTTP.post(url + "/api/queue", json={"name": "Fay"})
    assert r.status_code == 403 and r.json()["code"] == "blocked"
    r = HTTP.post(url + "/api/queue", json={"name": "Fay 2"}, headers=bearer(f["token"]))
    assert r.status_code == 403 and r.json()["code"] == "blocked"
    time.sleep(r.json()["retry_after_s"])  # the block under test runs out
    assert join(url, "Fay")["name"] == "Fay"


def test_lecturer_moves_pause_extend_maintenance(url: str) -> None:
    g = join(url, "Gus")
    HTTP.post(url + "/api/queue/confirm", headers=bearer(g["token"]))
    for n in ("Hal", "Ivy", "Jo"):
        join(url, n)
    beat = Heartbeat(url, g["token"])
    try:
        r = HTTP.post(url + "/api/queue/move", json={"name": "Jo", "position": 1}, headers=LECT)
        assert r.status_code == 200
        assert [w["name"] for w in queue(url)["waiting"]] == ["Jo", "Hal", "Ivy"]
        left = queue(url)["holder"]["time_left_s"]
        assert HTTP.post(url + "/api/queue/extend", json={"seconds": 30}, headers=LECT).is_success
        assert queue(url)["holder"]["time_left_s"] > left + 30 - SLACK_S
        assert HTTP.post(url + "/api/queue/pause", headers=LECT).status_code == 200
        a, b = queue(url), queue(url)
        assert a["paused"] and a["holder"]["slot_ends_at"] is None
        assert a["holder"]["time_left_s"] == b["holder"]["time_left_s"]  # frozen
        assert HTTP.post(url + "/api/queue/resume", headers=LECT).status_code == 200
        body = {"on": True, "message": "changing the beam"}
        assert HTTP.put(url + "/api/maintenance", json=body, headers=LECT).status_code == 200
        r = HTTP.post(url + "/api/queue", json={"name": "Kim"})
        assert r.status_code == 503 and "changing the beam" in r.json()["message"]
        snap = queue(url)
        assert snap["maintenance"] and snap["message"] == "changing the beam"
        # Maintenance takes the rig from Gus, who keeps the head of the queue.
        assert snap["holder"] is None
        assert [w["name"] for w in snap["waiting"]] == ["Gus", "Jo", "Hal", "Ivy"]
    finally:
        beat.stop()
    gus = sessions(url)["Gus"]
    assert gus["ended"] == "preempted" and gus["detail"] == "maintenance: changing the beam"


def test_every_change_by_a_non_holder_is_refused(url: str) -> None:
    # First: building the OpenAPI document holds the server's event loop for seconds on a
    # loaded machine, long enough for a heartbeat to miss its TTL.
    spec = HTTP.get(url + "/openapi.json").json()
    token = HTTP.post(url + "/api/lease", json={"name": "Lea"}).json()["token"]
    beat = Heartbeat(url, token)
    # Lea's slot must outlast the sweep (Max waits, so it would end after SLOT_S).
    assert HTTP.post(url + "/api/queue/extend", json={"seconds": 600}, headers=LECT).is_success
    try:
        waiting = join(url, "Max")["token"]
        bodies = {
            "/api/queue/remove": {"name": "Lea"},
            "/api/queue/move": {"name": "Max", "position": 1},
            "/api/queue/extend": {"seconds": 5},
            "/api/maintenance": {"on": True},
            "/api/reference": {"kind": "step", "amplitude": 0.1},
            "/api/controller": {"name": "joint_pd", "gains": {"kp": 1.0, "kd": 0.1}},
            "/api/controller/gains": {"gains": {"kp": 1.0}},
        }
        # Open to everyone by design: e-stop, the offline analyses on a copy of the rig
        # (simulation, identification, gain maps: an identification of the live rig needs
        # the lease, test_identify_api), taking a free lease, and your own place in the queue
        # (join, leave, confirm).
        anyone = {("post", "/api/estop"), ("post", "/api/simulate"), ("post", "/api/lease"),
                  ("post", "/api/identify"), ("post", "/api/maps"),
                  ("post", "/api/queue"), ("delete", "/api/queue"),
                  ("post", "/api/queue/confirm")}  # fmt: skip
        calls = [
            (method, path)
            for path, ops in spec["paths"].items()
            for method in ops
            if method != "get" and (method, path) not in anyone and "{" not in path
        ]
        must = {("put", "/api/controller"), ("patch", "/api/controller/gains"),
                ("put", "/api/reference"), ("post", "/api/run"), ("post", "/api/stop"),
                ("post", "/api/reset"), ("put", "/api/model"), ("post", "/api/queue/skip"),
                ("post", "/api/queue/remove"), ("post", "/api/queue/move"),
                ("post", "/api/queue/extend"), ("post", "/api/queue/pause"),
                ("post", "/api/queue/resume"), ("put", "/api/maintenance"),
                ("post", "/api/lease/preempt"), ("post", "/api/lease/release"),
                ("delete", "/api/lease"), ("post", "/api/lease/heartbeat")}  # fmt: skip
        assert must <= set(calls), must - set(calls)
        for method, path in calls:
            body = bodies.get(path, {})
            for who, headers, want in (("waiting", bearer(waiting), 403),
                                       ("garbage", bearer("nope\u00e9"), 403),
                                       ("nobody", {}, 401)):  # fmt: skip
                raw = {k: v.encode("utf-8") for k, v in headers.items()}
                r = HTTP.request(method, url + path, json=body, headers=raw)
                assert r.status_code == want, (who, method, path, r.status_code, r.text)
        snap = queue(url)
        assert holder(snap) == "Lea", sessions(url)
        assert snap["waiting"][0]["name"] == "Max"
    finally:
        beat.stop()


def test_lease_calls_keep_working(url: str) -> None:
    r = HTTP.post(url + "/api/lease", json={"name": "Ned"})
    assert r.status_code == 200
    ned = r.json()["token"]
    assert queue(url)["holder"]["name"] == "Ned"
    r = HTTP.post(url + "/api/lease", json={"name": "Oz"})
    assert r.status_code == 409 and r.json()["holder"] == "Ned"
    assert "/api/queue" in r.json()["message"]
    # Non-ASCII bearer tokens compare as bytes: refused, never a 500.
    raw = {"Authorization": "Bearer é☃".encode()}
    assert HTTP.delete(url + "/api/lease", headers=raw).status_code == 403
    assert HTTP.post(url + "/api/lease", json={"name": "Oz"}, headers=raw).status_code == 409
    assert HTTP.post(url + "/api/lease/heartbeat", headers=raw).status_code == 403
    r = HTTP.delete(url + "/api/lease", headers=bearer(ned))
    assert r.status_code == 200
    assert r.json()["released"] == "Ned" and r.json()["held"] is False
    assert r.json()["holder"] is None
    # Nobody waits: a direct POST /api/lease during the handover gap works, as it always did.
    assert HTTP.post(url + "/api/lease", json={"name": "Oz"}).status_code == 200
    # The lecturer revokes: Oz may not take it back straight away.
    r = HTTP.delete(url + "/api/lease", headers=LECT)
    assert r.json()["released"] == "Oz"
    r = HTTP.post(url + "/api/lease", json={"name": "Oz"})
    assert r.status_code == 403 and r.json()["code"] == "blocked"
    csv = HTTP.get(url + "/api/sessions.csv", headers=LECT)
    assert csv.status_code == 200 and csv.headers["content-type"].startswith("text/csv")
    lines = csv.text.splitlines()
    assert lines[0].startswith("id,name,role,offered_at,from,to")
    assert any(",Oz,student," in line and ",revoked," in line for line in lines[1:])
    assert HTTP.get(url + "/api/sessions.csv").status_code == 401
    for day in ("0001-01-01", "9999-12-31"):  # no epoch second, or no next day: 422, not 500
        r = HTTP.get(url + "/api/sessions", params={"day": day}, headers=LECT)
        assert r.status_code == 422 and r.json()["field"] == "day", r.text
    assert HTTP.get(url + "/api/sessions", headers=bearer(ned)).status_code == 403


def test_thirty_students_join_at_once(url: str) -> None:
    # Paused: nobody is offered the rig during the burst, so every answer's position is
    # still true when the last one arrives (an offer skipped mid-burst would shift them).
    assert HTTP.post(url + "/api/queue/pause", headers=LECT).status_code == 200
    n = 30
    barrier = threading.Barrier(n)
    answers: list[httpx.Response] = [None] * n  # type: ignore[list-item]

    def student(i: int) -> None:
        with httpx.Client(timeout=60.0) as client:
            barrier.wait()
            answers[i] = client.post(url + "/api/queue", json={"name": f"student {i:02d}"})

    threads = [threading.Thread(target=student, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert all(r is not None and r.status_code == 200 for r in answers)
    positions = sorted(r.json()["position"] for r in answers)
    assert positions == list(range(1, n + 1))  # no gap, no duplicate
    assert len({r.json()["token"] for r in answers}) == n
    snap = queue(url)
    assert sorted(w["name"] for w in snap["waiting"]) == [f"student {i:02d}" for i in range(n)]
    by_name = {r.json()["name"]: r.json()["position"] for r in answers}
    assert [by_name[w["name"]] for w in snap["waiting"]] == list(range(1, n + 1))
    # Each ETA: the places before yours, one slot and one handover each (nobody holds yet).
    etas = [w["eta_s"] for w in snap["waiting"]]
    assert etas == pytest.approx([i * (SLOT_S + HANDOVER_S) for i in range(n)])
    # The same name at once from ten browsers: one place.
    barrier = threading.Barrier(10)
    same: list[int] = []

    def twin() -> None:
        with httpx.Client(timeout=60.0) as client:
            barrier.wait()
            same.append(client.post(url + "/api/queue", json={"name": "Twin"}).status_code)

    twins = [threading.Thread(target=twin) for _ in range(10)]
    for t in twins:
        t.start()
    for t in twins:
        t.join(120)
    assert sorted(same) == [200] + [409] * 9


def test_restart_keeps_queue_sessions_and_runs(tmp_path: Path) -> None:
    data = tmp_path / "data"
    # A confirm time longer than a restart on a loaded machine: Sol's offer must still be
    # open when the restarted server first answers.
    slow_confirm = {"confirm_s": "60"}
    srv = start_class_server(data, **slow_confirm)
    url = srv.url
    try:
        p = join(url, "Pat")
        HTTP.post(url + "/api/queue/confirm", headers=bearer(p["token"]))
        beat = Heartbeat(url, p["token"])  # dies with the server
        assert HTTP.post(url + "/api/reset", headers=bearer(p["token"])).status_code == 200
        run = HTTP.post(url + "/api/run", headers=bearer(p["token"]), json={"duration_s": 0.3})
        run_id = run.json()["run_id"]
        wait_for(lambda: run_status(url, run_id) != "recording")
        tokens = {name: join(url, name)["token"] for name in ("Quin", "Rae", "Sol")}
        HTTP.post(url + "/api/queue/move", json={"name": "Sol", "position": 1}, headers=LECT)
        assert holder(queue(url)) == "Pat"
        # The queue is written behind the change (server.classroom.persist): the crash comes
        # once health says every write is done.
        wait_for(lambda: HTTP.get(url + "/api/health").json()["storage"]["pending_writes"] == 0)
    finally:
        srv.proc.send_signal(signal.SIGKILL)  # a crash: no shutdown at all
        srv.proc.wait(10)
        beat.stop()
    srv = start_class_server(data, **slow_confirm)
    url = srv.url
    try:
        snap = queue(url, tokens["Rae"])
        # Pat's slot was cut by the crash; Sol (moved to the head) is offered next.
        assert holder(snap) == "Sol" and snap["holder"]["phase"] == "offered"
        assert [w["name"] for w in snap["waiting"]] == ["Quin", "Rae"]
        assert snap["you"]["position"] == 2  # Rae's browser token survived the restart
        pat = sessions(url)["Pat"]
        assert pat["ended"] == "interrupted" and [r["id"] for r in pat["runs"]] == [run_id]
        # The run survived, closed complete (a FAULT fails the test, with its reason).
        closed = HTTP.get(f"{url}/api/runs/{run_id}").json()
        assert closed["status"] == "complete", (closed["end_reason"], closed["faults"])
        assert run_id in [r["id"] for r in HTTP.get(f"{url}/api/runs").json()]
        assert HTTP.post(url + "/api/queue/confirm", headers=bearer(tokens["Sol"])).is_success
    finally:
        assert srv.stop() == 0, srv.tail()
