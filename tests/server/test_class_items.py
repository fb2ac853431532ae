"""Class rules decided for issue 26: maintenance takes the rig from the student who holds it;
a paused queue freezes the clocks, not the rig; a rig left in E-STOP or FAULT after a slot is
never announced as homed. The first two on the queue itself (injected clock), the last on a
real server (a real E-STOP, a real slot end).
"""

from __future__ import annotations

import time
from collections.abc import Iterator

import httpx
import pytest
from server_harness import LECTURER_TOKEN, LiveServer, start_server

from server.classroom.queue import ClassQueue, QueueConfig
from server.errors import LeaseError

LECT = "lecturer"
CFG = QueueConfig(slot_s=60.0, confirm_s=30.0, handover_s=5.0, lease_ttl_s=10.0)


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def test_maintenance_stops_the_holder_who_goes_back_to_the_head() -> None:
    clock = Clock()
    q = ClassQueue(CFG, lecturer_token=LECT, clock=clock)
    ada = q.join("Ada")
    q.confirm(ada["token"])
    q.join("Ben")
    assert q.take_actions() == []
    q.set_maintenance(LECT, True, "new beam")
    (stop,) = q.take_actions()
    assert (stop.kind, stop.home, stop.reason) == ("stop", False, "maintenance")
    snap = q.snapshot()
    assert snap["holder"] is None and [w["name"] for w in snap["waiting"]] == ["Ada", "Ben"]
    with pytest.raises(LeaseError):
        q.operator(ada["token"])  # she may not operate during maintenance
    rec = q.store.sessions()[0]
    assert (rec.name, rec.ended, rec.detail) == ("Ada", "preempted", "maintenance: new beam")
    clock.t += 3600  # no offer and no slot clock while the rig is closed
    assert q.snapshot()["holder"] is None
    q.set_maintenance(LECT, False)
    snap = q.snapshot()
    assert snap["holder"]["name"] == "Ada" and snap["holder"]["phase"] == "offered"


def test_a_paused_queue_freezes_the_clocks_and_leaves_the_holder_the_rig() -> None:
    """Decided: pause stops the class's clocks (slot, confirm, handover), not the rig. The
    holder may go on operating; heartbeats still count (a closed browser still loses the slot).
    To take the rig away the lecturer preempts or starts maintenance."""
    clock = Clock()
    q = ClassQueue(CFG, lecturer_token=LECT, clock=clock)
    ada = q.join("Ada")
    q.confirm(ada["token"])
    q.join("Ben")
    for _ in range(2):
        clock.t += CFG.lease_ttl_s - 0.5
        q.heartbeat(ada["token"])
    q.pause(LECT)
    left = q.snapshot()["holder"]["time_left_s"]
    assert left == pytest.approx(CFG.slot_s - 2 * (CFG.lease_ttl_s - 0.5), abs=1e-9)
    for _ in range(12):  # 120 s paused, heartbeating every 10 s
        clock.t += CFG.lease_ttl_s - 0.5
        q.heartbeat(ada["token"])
        assert q.operator(ada["token"]) == "Ada"
    assert q.snapshot()["holder"]["time_left_s"] == pytest.approx(left, abs=1e-9)
    clock.t += CFG.lease_ttl_s  # no heartbeat: the slot ends even while paused
    snap = q.snapshot()
    assert snap["holder"] is None
    assert q.store.sessions()[0].ended == "expired"


@pytest.fixture(scope="module")
def srv(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    server = start_server(
        tmp_path_factory.mktemp("class-items"),
        viser="false",
        simulate_prewarm="false",
        slot_s="3",
        confirm_s="30",
        handover_s="0",
        lease_ttl_s="30",
    )
    yield server
    assert server.stop() == 0, server.tail()


def test_a_rig_left_in_estop_is_not_announced_as_homed(srv: LiveServer) -> None:
    lect = {"Authorization": f"Bearer {LECTURER_TOKEN}"}
    with httpx.Client(base_url=srv.url, timeout=30) as http:
        ada = http.post("/api/queue", json={"name": "Ada"}).json()["token"]
        assert http.post(
            "/api/queue/confirm", headers={"Authorization": f"Bearer {ada}"}
        ).is_success
        assert http.post("/api/queue", json={"name": "Ben"}).status_code == 200
        assert http.post("/api/estop").status_code == 200
        snap = http.get("/api/queue").json()
        deadline = time.monotonic() + 30
        while (snap["holder"] or {}).get("name") != "Ben":  # Ada's 3 s slot ends
            assert time.monotonic() < deadline, snap
            snap = http.get("/api/queue", params={"since": snap["version"], "wait_s": 5}).json()
        after = snap["rig_after_slot"]
        assert after is not None and after["homed"] is False, after
        assert after["mode"] == "ESTOP" and after["reason"] == "expired"
        http.post("/api/reset", headers=lect)
