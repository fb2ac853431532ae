"""The 3D scene in its own process (``FLEXLAB_SCENE_PROCESS=true``), against a real server.

One server on loopback with the setting on. A run is written into its data directory before it
starts (``recorded_runs``), so the replayed rows are known from the CSV alone; a live step run
is recorded by the server itself and its CSV is what the viewers must have seen. Scripted
viewers (``devkit/viewers.py``) talk viser's websocket through the server's relay.
"""

from __future__ import annotations

import bisect
import logging
import math
import os
import signal
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from devkit.live_server import LiveServer, start_server, wait_for, wait_run_closed
from devkit.viewers import Viewer, decode_viser_frame
from server.config import Settings
from server.lab import Lab
from server.viz import BeamScene
from tests.server.recorded_runs import RunSpec, write_runs
from tests.server.test_replay_api import csv_rows, row_at

TAG = "fedcba9876543210fedcba9876543210"  # the page's view tag (32 hex digits, like the console)


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[LiveServer, httpx.Client]]:
    data = tmp_path_factory.mktemp("scene-process")
    write_runs(data, [RunSpec(kp=2.0, kd=0.5, duration=3.0)])  # run 1, for the replay
    # No simulation worker: the server's spawned children are then the loop and the scene.
    server = start_server(data, scene_process="true", lease_ttl_s="600", simulate_prewarm="false")
    try:
        with httpx.Client(base_url=server.url, timeout=10.0) as client:
            token = client.post("/api/lease", json={"name": "scene test"}).json()["token"]
            client.headers["Authorization"] = f"Bearer {token}"
            yield server, client
    finally:
        assert server.stop() == 0, server.tail()


def ws_base(server: LiveServer) -> str:
    return server.url.replace("http://", "ws://")


def listening_socket_inodes(port: int) -> set[str]:
    """Inodes of the TCP sockets listening on ``port`` (Linux /proc/net/tcp{,6})."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with open(table) as f:
            for line in f.readlines()[1:]:
                cols = line.split()
                local, state, inode = cols[1], cols[3], cols[9]
                if state == "0A" and int(local.rsplit(":", 1)[1], 16) == port:  # 0A: LISTEN
                    found.add(inode)
    return found


def socket_inodes(pid: int) -> set[str]:
    """Inodes of the sockets process ``pid`` holds open."""
    out = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:  # closed meanwhile
            continue
        if target.startswith("socket:["):
            out.add(target[len("socket:[") : -1])
    return out


def parent_pid(pid: int) -> int:
    with open(f"/proc/{pid}/stat") as f:
        # Field 4 (after the parenthesised name, which may hold spaces).
        return int(f.read().rsplit(")", 1)[1].split()[1])


def hub_angle(message: dict) -> float:
    """The hub's angle [rad] from viser's orientation message (a rotation about z)."""
    w, _, _, z = message["wxyz"]
    return 2.0 * math.atan2(z, w)


def is_hub(message: dict) -> bool:
    return message["type"] == "SetOrientationMessage" and message.get("name") == "/hub"


def nearest(sorted_values: list[float], x: float) -> float:
    i = bisect.bisect_left(sorted_values, x)
    near = sorted_values[max(i - 1, 0) : i + 1]
    return min(near, key=lambda a: abs(a - x))


#: [rad] a drawn hub angle "is" a CSV row's within this: atan2 of the quaternion viser sends
#: round-trips to ~1e-15 rad, far below the ~1e-4 rad a row moves the hub during the rise.
ROW_TOL_RAD = 1e-9


def drawn_rows(viewer: Viewer, recorded: list[float], want: int, timeout: float) -> set[float]:
    """Distinct nonzero hub angles the viewer was sent that are rows of ``recorded`` (sorted);
    reads its websocket until ``want`` of them arrived."""
    deadline = time.monotonic() + timeout
    while True:
        angles = [hub_angle(m) for m in viewer.seen if is_hub(m)]
        moved = [a for a in angles if abs(a) > 1e-3]
        matched = {a for a in moved if abs(nearest(recorded, a) - a) < ROW_TOL_RAD}
        if len(matched) >= want:
            return matched
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            misses = [(a, nearest(recorded, a) - a) for a in moved[-10:]]
            raise AssertionError(f"{len(matched)} of {want} drawn rows; last misses {misses}")
        try:
            data = viewer.ws.recv(timeout=remaining)
        except TimeoutError:
            continue
        viewer.seen.extend(decode_viser_frame(data))


def test_the_scene_runs_in_a_child_process_that_owns_the_viser_port(
    served: tuple[LiveServer, httpx.Client],
) -> None:
    server, client = served
    viz = client.get("/api/viz").json()
    pid, port = viz["scene_pid"], viz["port"]
    assert pid != server.proc.pid
    assert parent_pid(pid) == server.proc.pid  # the server's own child
    # Independent of what the API says: the kernel's socket table names viser's listener,
    # and that socket is the child's, not the server's.
    listeners = listening_socket_inodes(port)
    assert listeners, f"nothing listens on the scene's port {port}"
    assert listeners & socket_inodes(pid)
    assert not listeners & socket_inodes(server.proc.pid)


def test_a_viewer_sees_the_beam_follow_a_step_run(
    served: tuple[LiveServer, httpx.Client],
) -> None:
    server, client = served
    viewer = Viewer(ws_base(server))
    try:
        viewer.wait_for(lambda m: m.get("name") == "/hub")  # the scene as it is, at connect
        r = client.put(
            "/api/controller", json={"name": "joint_pd", "gains": {"kp": 1.5, "kd": 0.6}}
        )
        assert r.status_code == 200, r.text
        assert client.put("/api/reference", json={"kind": "step", "amplitude": 0.3}).is_success
        r = client.post("/api/run", json={"duration_s": 1.5})
        assert r.status_code == 200, r.text
        run_id = r.json()["run_id"]
        # The shared scene moves with the run (the rig starts at rest at 0 rad).
        wait_for(lambda: client.get("/api/viz").json()["hub_angle"] > 0.05, 15, "the 3D hub moving")
        meta = wait_run_closed(client, run_id)
        names, rows = csv_rows(server.data_dir, run_id)
        recorded = sorted({r[names.index("hub_angle")] for r in rows})
        # The hub orientations the viewer got are rows of the run's CSV: the child drew the
        # loop's own rows.
        matched = drawn_rows(viewer, recorded, want=10, timeout=10.0)
        assert meta["end_reason"] == "run complete", (meta["end_reason"], meta["faults"])
        # 10 distinct frames of a 1.5 s run (drawn at up to 30/s), reaching up the step.
        assert max(matched) > 0.1, sorted(matched)
    finally:
        viewer.close()


def test_a_viewers_own_replay_is_drawn_by_the_child(
    served: tuple[LiveServer, httpx.Client],
) -> None:
    server, client = served
    names, rows = csv_rows(server.data_dir, 1)
    want = row_at(names, rows, 1.2)
    t_rel = want["t"] - rows[0][names.index("t")]
    assert abs(want["hub_angle"]) > 0.05  # so the live rig (near 0.3 rad or 0) tells apart
    viewer = Viewer(ws_base(server), view=TAG)
    try:
        viewer.wait_for(lambda m: m.get("name") == "/hub")
        # The child knows the tag once viser made the connection a client.
        wait_for(
            lambda: client.put(
                f"/api/viz/views/{TAG}", json={"run_id": 1, "t_s": 1.2, "playing": False}
            ).json()["connected"],
            15,
            "the tagged view connected in the child",
        )
        view = wait_for(
            lambda: (
                (v := client.get(f"/api/viz/views/{TAG}").json())
                and v.get("source") == "replay"
                and abs(v["t"] - t_rel) < 1e-9
                and v
            ),
            15,
            "the child drawing the CSV row for this view",
        )
        # Same row, same numbers (the CSV's shortest-repr floats round-trip exactly).
        assert view["hub_angle"] == pytest.approx(want["hub_angle"], abs=1e-12)
        assert view["reference"] == pytest.approx(want["reference"], abs=1e-12)
        assert view["clock"]["run_id"] == 1
        # The shared scene (every other viewer) stays live: its time is the loop's, moving on.
        t0 = client.get("/api/viz").json()["t"]
        wait_for(lambda: client.get("/api/viz").json()["t"] > t0, 10, "the live scene moving on")
        assert abs(client.get("/api/viz").json()["t"] - t_rel) > 1e-6
        # The view's own hub went to the replayed angle on its websocket.
        viewer.wait_for(lambda m: is_hub(m) and abs(hub_angle(m) - want["hub_angle"]) < 1e-9, 10)
        assert client.delete(f"/api/viz/views/{TAG}").status_code == 204
        wait_for(
            lambda: client.get(f"/api/viz/views/{TAG}").json().get("source") == "shared",
            10,
            "the view back on the shared scene",
        )
    finally:
        viewer.close()


def test_a_model_change_reaches_the_child(served: tuple[LiveServer, httpx.Client]) -> None:
    _, client = served
    before = client.get("/api/viz/model").json()
    m0 = before["params"]["payload_mass"]
    mass = m0 + 0.05  # [kg] at the tip
    r = client.put("/api/model", json={"payload_mass": mass})
    assert r.status_code == 200, r.text
    # /api/viz/model is the model the child draws, asked over its pipe.
    after: dict[str, Any] = client.get("/api/viz/model").json()
    assert after["params"]["payload_mass"] == pytest.approx(mass, abs=1e-15)
    # A point mass at the tip adds Δm·(r_hub + L)² to the inertia about the hub (the rest is
    # unchanged; 1e-9 relative allows the sums' rounding) and lowers the first frequency.
    arm = after["params"]["hub_radius"] + after["params"]["beam_length"]
    added = after["total_inertia_kg_m2"] - before["total_inertia_kg_m2"]
    assert added == pytest.approx(0.05 * arm**2, rel=1e-9)
    assert after["system_omegas_rad_s"][0] < before["system_omegas_rad_s"][0]
    # Still drawing after the change: new frames arrive.
    frame = client.get("/api/viz").json()["frame"]
    wait_for(lambda: client.get("/api/viz").json()["frame"] > frame, 10, "frames after the change")


def spawned_children(pid: int) -> set[int]:
    """The multiprocessing children (``spawn_main``) of process ``pid``."""
    out = set()
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            if parent_pid(int(entry)) != pid:
                continue
            with open(f"/proc/{entry}/cmdline", "rb") as f:
                cmd = f.read()
        except OSError:  # gone meanwhile
            continue
        if b"spawn_main" in cmd:
            out.add(int(entry))
    return out


def test_after_a_loop_restart_the_child_reads_the_new_ring(
    served: tuple[LiveServer, httpx.Client],
) -> None:
    server, client = served
    scene_pid = client.get("/api/viz").json()["scene_pid"]
    listener = httpx.get(client.get("/api/health").json()["estop"]["http"], timeout=10).json()
    # The server's spawned children: the scene, the E-STOP listener and the loop.
    loops = spawned_children(server.proc.pid) - {scene_pid, listener["listener_pid"]}
    assert loops == {listener["loop_pid"]}, (loops, listener)
    old_t = client.get("/api/viz").json()["t"]
    assert old_t > 1.0  # the first loop has run for a while (the runs above)
    os.kill(loops.pop(), signal.SIGKILL)
    wait_for(lambda: not client.get("/api/health").json()["loop_alive"], 10, "the loop down")
    r = client.post("/api/reset")
    assert r.status_code == 200 and r.json()["mode"] == "IDLE", r.text
    # A new loop process starts its clock at 0 in a new ring: the child draws its rows only
    # if it was pointed at that ring (the old one stays at the dead loop's last row, old_t).
    wait_for(lambda: client.get("/api/viz").json()["t"] < old_t, 15, "the new loop's rows drawn")
    # And they move the drawn hub: a step run from rest.
    assert client.put("/api/reference", json={"kind": "step", "amplitude": 0.3}).is_success
    r = client.post("/api/run", json={"duration_s": 1.5})
    assert r.status_code == 200, r.text
    run_id = r.json()["run_id"]
    wait_for(lambda: client.get("/api/viz").json()["hub_angle"] > 0.05, 15, "the hub moving")
    wait_run_closed(client, run_id)
    assert client.get("/api/viz").json()["scene_pid"] == scene_pid  # the same child


def test_a_dead_scene_process_is_replaced_and_viewers_see_the_beam_again(
    served: tuple[LiveServer, httpx.Client],
) -> None:
    server, client = served
    before = client.get("/api/viz").json()
    os.kill(before["scene_pid"], signal.SIGKILL)
    after = wait_for(
        lambda: (
            (v := client.get("/api/viz"))
            and v.status_code == 200
            and v.json()["scene_pid"] != before["scene_pid"]
            and v.json()
        ),
        30,
        "a new scene process",
    )
    assert after["scene_restarts"] == before["scene_restarts"] + 1
    assert parent_pid(after["scene_pid"]) == server.proc.pid
    assert listening_socket_inodes(after["port"]) & socket_inodes(after["scene_pid"])
    # The control loop did not notice: the same loop, alive, never faulted by it.
    assert client.get("/api/health").json()["loop_alive"] is True
    # A viewer (a page's viser client reconnecting) gets the scene from the new child, and
    # it follows the loop: a step from wherever the last test left the hub.
    viewer = Viewer(ws_base(server))
    try:
        viewer.wait_for(lambda m: m.get("name") == "/hub")
        start = client.get("/api/viz").json()["hub_angle"]
        target = 0.0 if start > 0.15 else 0.3
        assert client.put("/api/reference", json={"kind": "step", "amplitude": target}).is_success
        run_id = client.post("/api/run", json={"duration_s": 1.5, "home": False}).json()["run_id"]
        wait_for(
            lambda: abs(client.get("/api/viz").json()["hub_angle"] - start) > 0.05,
            15,
            "the new child's hub moving",
        )
        wait_run_closed(client, run_id)
    finally:
        viewer.close()


def test_with_a_loop_thread_the_scene_falls_back_to_the_servers_process(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    # A loop thread's ring is this process's memory: no other process can read it.
    settings = Settings(
        data_dir=tmp_path,
        loop_runner="thread",
        scene_process=True,
        viser_port=0,
        simulate_prewarm=False,
    )
    lab = Lab(settings)
    interval = sys.getswitchinterval()  # a loop thread's start lowers it process-wide
    try:
        with caplog.at_level(logging.WARNING, logger="flexlab.lab"):
            lab.start()
        assert isinstance(lab.scene, BeamScene)
        assert "scene_process needs the process loop runner" in caplog.text
    finally:
        lab.close()
        sys.setswitchinterval(interval)
