"""Lease rules, e-stop from a viewer, and runs surviving a restart — on a server of their own
(short lease TTL, its own data directory, restarted in the middle)."""

from __future__ import annotations

import json
import signal
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from server_harness import LECTURER_TOKEN, LiveServer, start_server, wait_for

from server.client import LabClient, LabClientError

TTL_S = 3.0
HTTP = httpx.Client(timeout=30.0)  # generous: the machine running the tests is shared
RESTARTED = {"lease_ttl_s": str(TTL_S), "viser": "false", "simulate_prewarm": "false"}


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("restart-data")


@pytest.fixture(scope="module")
def server(data_dir: Path) -> Iterator[LiveServer]:
    srv = start_server(data_dir, lease_ttl_s=str(TTL_S), viser="false")
    yield srv
    srv.stop()


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def acquire(url: str, name: str) -> httpx.Response:
    return HTTP.post(url + "/api/lease", json={"name": name})


def test_lease_conflict_heartbeat_expiry_and_revoke(server: LiveServer) -> None:
    url = server.url
    a = acquire(url, "alice")
    assert a.status_code == 200
    token_a = a.json()["token"]
    assert a.json()["ttl_s"] == TTL_S
    # Someone else: 409 naming the holder; their changes are refused.
    b = acquire(url, "bob")
    assert b.status_code == 409
    assert b.json()["holder"] == "alice" and "alice" in b.json()["message"]
    r = HTTP.put(url + "/api/reference", json={"kind": "step", "amplitude": 0.1})
    assert r.status_code == 401 and r.json()["holder"] == "alice"
    # Heartbeats keep it alive past several TTLs.
    for _ in range(6):
        time.sleep(TTL_S / 2)  # the heartbeat period under test
        assert HTTP.post(url + "/api/lease/heartbeat", headers=bearer(token_a)).status_code == 200
    lease = HTTP.get(url + "/api/lease").json()
    assert lease["held"] and lease["holder"] == "alice"
    assert "token" not in lease
    # Without a heartbeat it expires: bob gets it, alice's token is worthless.
    time.sleep(TTL_S * 1.3)  # waiting for the expiry under test
    assert HTTP.get(url + "/api/lease").json()["held"] is False
    b = acquire(url, "bob")
    assert b.status_code == 200
    token_b = b.json()["token"]
    r = HTTP.post(url + "/api/lease/heartbeat", headers=bearer(token_a))
    assert r.status_code == 403 and r.json()["holder"] == "bob"
    r = HTTP.put(url + "/api/reference", json={"kind": "step", "amplitude": 0.1},
                  headers=bearer(token_a))  # fmt: skip
    assert r.status_code == 403
    # A wrong "lecturer" cannot revoke; the lecturer can.
    assert HTTP.delete(url + "/api/lease", headers=bearer("not-the-lecturer")).status_code == 403
    # Non-ASCII tokens compare as bytes: refused like any wrong token, never a 500.
    raw = {"Authorization": "Bearer ünïcode☃".encode()}
    assert HTTP.delete(url + "/api/lease", headers=raw).status_code == 403
    assert HTTP.post(url + "/api/lease", json={"name": "eve"}, headers=raw).status_code == 409
    r = HTTP.put(url + "/api/reference", json={"kind": "step", "amplitude": 0.1}, headers=raw)
    assert r.status_code == 403
    r = HTTP.delete(url + "/api/lease", headers=bearer(LECTURER_TOKEN))
    assert r.status_code == 200 and r.json()["released"] == "bob"
    assert r.json()["held"] is False and r.json()["holder"] is None
    assert HTTP.post(url + "/api/lease/heartbeat", headers=bearer(token_b)).status_code == 403
    # The holder can give it back.
    c = acquire(url, "carol").json()["token"]
    assert HTTP.delete(url + "/api/lease", headers=bearer(c)).status_code == 200
    assert HTTP.get(url + "/api/lease").json()["held"] is False


def test_viewer_estop_without_lease(server: LiveServer) -> None:
    """Anyone may hit e-stop: zero torque, latched; only the operator resets."""
    url = server.url
    with LabClient(url) as op:
        op.acquire_lease("operator")  # heartbeats in the background
        assert op.state().mode == "IDLE"
        op.set_controller("open_loop", profile="constant", amplitude=0.05)  # a gentle push
        run_id = op.run().run_id
        assert run_id is not None
        time.sleep(0.3)  # let the run move (not a synchronisation)
        r = HTTP.post(url + "/api/estop")  # a viewer: no token
        assert r.status_code == 200 and r.json()["mode"] == "ESTOP"
        state = HTTP.get(url + "/api/state").json()
        assert state["mode"] == "ESTOP"
        assert state["sample"]["torque"] == 0.0
        with pytest.raises(LabClientError) as refused:
            op.run()
        assert refused.value.status == 409  # latched until reset
        assert HTTP.post(url + "/api/reset").status_code == 401  # the viewer cannot reset
        meta = op.wait_for_run(run_id).model_dump()
        assert meta["faults"], "the run must record why it ended"
        assert meta["faults"][0]["to"] == "ESTOP", meta["faults"]  # no FAULT came first
        assert meta["end_reason"] == "emergency stop"
        assert meta["mode_after"] == "ESTOP"
        assert op.reset().mode == "IDLE"


def test_model_change_only_while_idle(server: LiveServer) -> None:
    with LabClient(server.url, timeout=30) as op:
        op.acquire_lease("modeller")
        op.reset()
        model = op.set_model(n_modes=4, payload_mass=0.05, backlash_rad=0.002)
        assert model.n_modes == 4 and model.params["payload_mass"] == 0.05
        assert model.actuator is not None and model.actuator["backlash_rad"] == 0.002
        assert op.model().n_modes == 4
        op.set_reference("step", amplitude=0.0)
        op.run()
        with pytest.raises(LabClientError) as refused:
            op.set_model(n_modes=3)
        assert refused.value.status == 409 and refused.value.code == "conflict"
        op.stop()
        assert op.set_model(n_modes=5).n_modes == 5


def test_simulate_leaves_the_live_rig_alone(server: LiveServer) -> None:
    url = server.url

    # The previous test's lease ended its slot, and a slot's end stops and homes the rig
    # (RUNNING "homing") from the queue's timer thread, a moment after the release: the rig
    # may still be IDLE before the homing starts. Compare against it once the queue says the
    # rig has been made safe, and it is at rest.
    def at_rest() -> bool:
        handover = HTTP.get(url + "/api/queue").json()["handover"]
        if handover is not None and handover["making_safe"]:
            return False
        return HTTP.get(url + "/api/state").json()["mode"] == "IDLE"

    wait_for(at_rest, 60, "rig made safe and idle")
    before = HTTP.get(url + "/api/state").json()
    body = {
        "controller": {"name": "joint_pd", "gains": {"kp": 1.5, "kd": 0.6}},
        "reference": {"kind": "step", "amplitude": 1.57},
        "duration_s": 3.0,
        "decimate": 10,
        "fields": ["t", "hub_angle", "tip_angle", "torque"],
    }
    r = HTTP.post(url + "/api/simulate", json=body, timeout=60)
    assert r.status_code == 200, r.text
    sim = r.json()
    assert sim["mode"] == "IDLE" and sim["reason"] == "run complete"
    assert len(sim["signals"]["t"]) == 300
    # The PD brings the hub near 1.57 rad within 3 s (virtual time, same loop code as live).
    assert abs(sim["signals"]["hub_angle"][-1] - 1.57) < 0.05
    assert sim["metrics"]["step_hub_angle"]["target"] == 1.57
    after = HTTP.get(url + "/api/state").json()
    assert after["mode"] == before["mode"]
    assert after["controller"] == before["controller"]
    assert after["reference"] == before["reference"]
    assert after["sample_seq"] > before["sample_seq"]


def test_restart_keeps_runs(server: LiveServer, data_dir: Path) -> None:
    """Runs are on disk as they happen: a crash (SIGKILL, no shutdown at all) keeps the
    finished run intact and the one in progress as "interrupted"; the next server lists both,
    carries on numbering, and its own graceful stop closes its run properly."""
    url = server.url
    with LabClient(url) as op:
        op.acquire_lease("recorder")
        op.reset()
        op.set_reference("step", amplitude=0.1)
        done_id = op.run(0.3).run_id
        assert done_id is not None
        op.wait_for_run(done_id)
        meta = HTTP.get(f"{url}/api/runs/{done_id}").json()
        assert meta["end_reason"] == "run complete", (meta["end_reason"], meta["faults"])
        csv = HTTP.get(f"{url}/api/runs/{done_id}/data.csv").text
        cut_id = op.run().run_id
        time.sleep(0.3)  # record something before the crash
        server.proc.send_signal(signal.SIGKILL)
        server.proc.wait(10)
        op.token = None  # the lease died with the server
    restarted = start_server(data_dir, **RESTARTED)
    try:
        url = restarted.url
        assert HTTP.get(f"{url}/api/runs/{done_id}").json() == meta
        assert HTTP.get(f"{url}/api/runs/{done_id}/data.csv").text == csv
        cut = HTTP.get(f"{url}/api/runs/{cut_id}").json()
        assert cut["status"] == "interrupted" and cut["n_samples"] > 0
        lines = HTTP.get(f"{url}/api/runs/{cut_id}/data.csv").text.splitlines()
        assert len(lines) - 1 == cut["n_samples"]
        assert [r["id"] for r in HTTP.get(f"{url}/api/runs").json()][-2:] == [done_id, cut_id]
        with LabClient(url) as op:
            op.acquire_lease("again")
            op.reset()
            new_id = op.run().run_id
            assert new_id == cut_id + 1
            time.sleep(0.3)  # a run in progress when the server is asked to stop
            op.release_lease()
    finally:
        assert restarted.stop() == 0  # SIGINT: graceful, the run is stopped and closed
    on_disk = json.loads((data_dir / f"run-{new_id:06d}" / "meta.json").read_text())
    # Closed, not left "recording": a run with no duration ended by the shutdown is "stopped".
    assert on_disk["status"] == "stopped" and on_disk["n_samples"] > 0
