"""When parts of the server fail, it says so everywhere and keeps its promises (issue 13).

Each test runs its own real server (``server_harness``) with its own loop process.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import httpx
import pytest
from server_harness import LECTURER_TOKEN, LiveServer, start_server
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from devkit.tmpfs import mounted_tmpfs

pytestmark = pytest.mark.slow


def _children(pid: int) -> list[int]:
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        # pid (comm) state ppid ...: comm may hold spaces, so split after its ")"
        if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
            out.append(int(entry.name))
    return out


def _loop_pid(server: LiveServer) -> int:
    """The loop process, as the rig core's E-STOP listener names it (the server's other
    multiprocessing child), checked to be a child of the server."""
    url = httpx.get(server.url + "/api/health", timeout=10.0).json()["estop"]["http"]
    pid = httpx.get(url, timeout=10.0).json()["loop_pid"]
    assert pid in _children(server.proc.pid), (pid, _children(server.proc.pid))
    return pid


def _operator(server: LiveServer) -> httpx.Client:
    # The lecturer may operate at any time: no lease hand-over to wait for.
    # 120 s: the first simulation spawns its worker process (seconds of imports under load).
    return httpx.Client(
        base_url=server.url, timeout=120.0, headers={"Authorization": f"Bearer {LECTURER_TOKEN}"}
    )


def _poll(fn, timeout: float = 10.0, every: float = 0.02):
    deadline = time.monotonic() + timeout
    while True:
        value = fn()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError("condition not reached in time")
        time.sleep(every)


@pytest.fixture
def server(tmp_path: Path):
    srv = start_server(tmp_path / "data", simulate_prewarm="false", viser="false")
    yield srv
    srv.stop()


def test_loop_killed_mid_run_is_reported_everywhere_and_reset_restores(
    server: LiveServer,
) -> None:
    op = _operator(server)
    assert (
        op.put("/api/controller", json={"name": "joint_pd", "gains": {"kp": 2.0}}).status_code
        == 200
    )
    ref = {"kind": "step", "amplitude": 0.2}
    assert op.put("/api/reference", json=ref).status_code == 200
    with connect(server.ws_url, max_size=None) as ws:
        ws.recv(timeout=5)  # the stream is live
        r = op.post("/api/run", json={"duration_s": 30})
        assert r.status_code == 200, r.text
        run_id = r.json()["run_id"]
        os.kill(_loop_pid(server), signal.SIGKILL)
        # The stream closes with a reason (1011), it does not go silent.
        deadline = time.monotonic() + 30.0
        with pytest.raises(ConnectionClosed) as closed:
            while time.monotonic() < deadline:
                ws.recv(timeout=5)
    assert closed.value.rcvd is not None and closed.value.rcvd.code == 1011
    assert closed.value.rcvd.reason.startswith("control loop down")

    health = op.get("/api/health")
    assert health.status_code == 200
    h = health.json()
    assert (h["status"], h["mode"], h["loop_alive"]) == ("loop_down", "FAULT", False)
    assert h["reason"]
    state = op.get("/api/state")
    assert state.status_code == 200 and state.json()["mode"] == "FAULT"
    # Every endpoint: a 200 or a clear 503 loop_down, never a 500.
    for method, path, body in (
        ("GET", "/api/controller", None),
        ("GET", "/api/reference", None),
        ("PUT", "/api/controller", {"name": "joint_pd"}),
        ("PATCH", "/api/controller/gains", {"gains": {"kp": 1.0}}),
        ("PUT", "/api/reference", ref),
        ("POST", "/api/run", {"duration_s": 1}),
        ("POST", "/api/stop", None),
        ("PUT", "/api/model", {}),
    ):
        r = op.request(method, path, json=body)
        assert r.status_code == 503, (method, path, r.status_code, r.text)
        assert r.json()["code"] == "loop_down" and r.headers["retry-after"] == "1"
    for method, path, body in (
        ("GET", "/api/schema", None),
        ("GET", "/api/model", None),
        ("GET", "/api/runs", None),
        ("POST", "/api/estop", None),
        ("POST", "/api/simulate", {"duration_s": 0.2, "decimate": 10}),
    ):
        r = op.request(method, path, json=body)
        assert r.status_code == 200, (method, path, r.status_code, r.text)
    # The simulation ran the controller that was live.
    assert op.post("/api/simulate", json={"duration_s": 0.1}).json()["controller"]["name"] == (
        "joint_pd"
    )
    # A new stream client is told the same, at once.
    with connect(server.ws_url, max_size=None) as ws2, pytest.raises(ConnectionClosed) as again:
        ws2.recv(timeout=5)
    assert again.value.rcvd is not None and again.value.rcvd.code == 1011

    meta = _poll(lambda: (m := op.get(f"/api/runs/{run_id}").json())["status"] != "recording"
                 and m["status"] != "finishing" and m)  # fmt: skip
    assert meta["status"] == "faulted", meta
    assert meta["faults"], meta
    # The kill's reason: no other FAULT came first.
    assert meta["end_reason"] == h["reason"], meta

    r = op.post("/api/reset")
    assert r.status_code == 200 and r.json()["mode"] == "IDLE", r.text
    assert op.get("/api/controller").json() == {
        **op.get("/api/controller").json(),
        "name": "joint_pd",
    }
    assert op.get("/api/controller").json()["gains"]["kp"] == 2.0
    assert op.get("/api/reference").json()["amplitude"] == 0.2
    assert op.get("/api/health").json()["loop_alive"] is True
    with connect(server.ws_url, max_size=None) as ws3:
        assert ws3.recv(timeout=5)  # streaming again
    assert op.post("/api/run", json={"duration_s": 0.2}).status_code == 200


def test_run_limits_are_refused_naming_the_field(tmp_path: Path) -> None:
    srv = start_server(
        tmp_path / "data",
        simulate_prewarm="false",
        viser="false",
        run_max_s="2",
        data_max_bytes=str(2_000_000),
    )
    try:
        op = _operator(srv)
        r = op.post("/api/run", json={"duration_s": 2.5})
        assert r.status_code == 422 and r.json()["field"] == "duration_s"
        assert "FLEXLAB_RUN_MAX_S" in r.json()["message"]
        # 1 MB already used; 2 s at 1 kHz may take 2001 rows x 600 B = 1.2 MB: over 2 MB.
        filler = srv.data_dir / "old-data.bin"
        filler.write_bytes(b"\0" * 1_000_000)
        r = op.post("/api/run", json={"duration_s": 2})
        assert r.status_code == 422, r.text
        assert (r.json()["code"], r.json()["field"]) == ("over_budget", "duration_s")
        assert op.get("/api/state").json()["mode"] == "IDLE"
        filler.unlink()
        # A run without a duration stops by itself after run_max_s (here 2 s).
        r = op.post("/api/run")
        assert r.status_code == 200 and r.json()["loop_run"]["duration_s"] == 2.0, r.text
    finally:
        srv.stop()


@pytest.fixture
def small_disk(tmp_path: Path):
    """A 4 MB tmpfs as the data directory (root only), unmounted afterwards."""
    with mounted_tmpfs(tmp_path / "disk", "4m", skip_if_refused=False) as mnt:
        yield mnt


def test_storage_failures_keep_the_rig_safe_and_are_reported_once(
    small_disk: Path, tmp_path: Path
) -> None:
    data = small_disk / "runs"
    log = tmp_path / "server.log"  # off the small disk: it must stay writable
    srv = start_server(
        data,
        log_path=log,
        simulate_prewarm="false",
        viser="false",
        database_url=f"sqlite:///{tmp_path / 'lab.db'}",  # off the small disk too
    )
    try:
        op = _operator(srv)
        # Read-only data directory: the run is refused before the loop starts.
        subprocess.run(["mount", "-o", "remount,ro", str(small_disk)], check=True)
        r = op.post("/api/run", json={"duration_s": 1})
        assert r.status_code == 507 and r.json()["code"] == "insufficient_storage", r.text
        assert op.get("/api/state").json()["mode"] == "IDLE"
        subprocess.run(["mount", "-o", "remount,rw", str(small_disk)], check=True)
        # Space runs out mid-run: the run stops (safe), the record says why.
        r = op.post("/api/run", json={"duration_s": 5})
        assert r.status_code == 200, r.text
        run_id = r.json()["run_id"]
        _poll(lambda: op.get(f"/api/runs/{run_id}").json()["n_samples"] > 100)
        assert op.get("/api/state").json()["mode"] == "RUNNING", op.get(f"/api/runs/{run_id}").text
        filler = small_disk / "filler"
        subprocess.run(["dd", "if=/dev/zero", f"of={filler}", "bs=64k"], capture_output=True)
        state = _poll(lambda: (s := op.get("/api/state").json())["recording"]["error"] and s)
        assert "No space left" in state["recording"]["error"]
        assert _poll(lambda: op.get("/api/state").json()["mode"] == "IDLE")
        filler.unlink()  # space comes back
        meta = _poll(lambda: (m := op.get(f"/api/runs/{run_id}").json())["status"]
                     not in ("recording", "finishing") and m)  # fmt: skip
        assert meta["status"] == "faulted" and "No space left" in meta["recording_error"]
        csv = op.get(f"/api/runs/{run_id}/data.csv").text.splitlines()[1:]
        t = [float(line.split(",")[0]) for line in csv]
        assert len(t) == meta["rows_recorded"] > 100
        assert all(b > a for a, b in zip(t, t[1:], strict=False)), "duplicated rows"
        assert meta["samples_lost"] == meta["cycles_executed"] - meta["rows_recorded"]
        # Logged once, not once per pump tick.
        assert srv.tail(100_000).count("recording stopped") == 1
        # The next run records again.
        r = op.post("/api/run", json={"duration_s": 0.2})
        assert r.status_code == 200, r.text
    finally:
        srv.stop()
