"""A web tier that vanishes or freezes mid-run, against real server processes.

The rule (README, "Rig core and web tier"): the web tier *vanishing* (SIGKILL, a crash) stops
the run at once — the loop process sees its command pipe close, faults with a reason naming
the web tier, writes torque 0, deactivates the rig and exits, and the E-STOP listener exits
with it; the next server start lists the run as interrupted. The web tier *freezing* (SIGSTOP)
is not noticed by the rig: the run goes on, and is recorded in full once the web tier resumes
(the loop's ring keeps ``ring_seconds`` of samples for it).
"""

from __future__ import annotations

import os
import re
import signal
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from server_harness import LECTURER_TOKEN, start_server, wait_for, wait_run_closed

AUTH = {"Authorization": f"Bearer {LECTURER_TOKEN}"}


def gone(pid: int) -> bool:
    """The process has exited (a zombie not yet reaped counts: it runs no code)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return True
    return stat.rsplit(")", 1)[1].split()[0] in ("Z", "X")


def pids(client: httpx.Client) -> tuple[str, int, int]:
    url = client.get("/api/health").json()["estop"]["http"]
    info = httpx.get(url, timeout=2.0).json()
    return url, info["loop_pid"], info["listener_pid"]


def run(client: httpx.Client, duration_s: float) -> int:
    assert client.put("/api/reference", json={"kind": "step", "amplitude": 0.3}).status_code == 200
    r = client.post("/api/run", json={"duration_s": duration_s, "home": False})
    assert r.status_code == 200, r.text
    return r.json()["run_id"]


def torque_while_running(client: httpx.Client) -> bool:
    """The run needs torque now; an unprovoked end of the run (a FAULT) fails the test here."""
    state = client.get("/api/state").json()
    assert state["mode"] == "RUNNING", (state["mode"], state["reason"])
    return abs(state["sample"]["torque"]) > 1e-3


def test_sigkill_of_the_web_tier_stops_the_run_at_once(tmp_path: Path) -> None:
    server = start_server(tmp_path, viser="false")
    loop_pid = listener_pid = 0
    try:
        with httpx.Client(base_url=server.url, timeout=15.0, headers=AUTH) as client:
            url, loop_pid, listener_pid = pids(client)
            run_id = run(client, 60.0)
            wait_for(lambda: torque_while_running(client), 10, "torque while running")
        server.proc.kill()
        server.proc.wait(10)
        # The loop process leaves at once (its pipe closed); the listener within its 1 s poll.
        wait_for(lambda: gone(loop_pid), 10, "the loop process exits")
        wait_for(lambda: gone(listener_pid), 10, "the E-STOP listener exits")
        with pytest.raises(httpx.TransportError):
            httpx.post(url, timeout=1.0)
        log = server.tail(20000)
        line = re.search(r"flexlab loop \(pid (\d+)\): the server \(web tier\) is gone.*", log)
        assert line is not None, log
        assert int(line.group(1)) == loop_pid
        # The loop's own record after the fault: FAULT with exactly zero torque, during the run.
        assert "was RUNNING, run " in line.group(0), line.group(0)
        assert "now mode FAULT, torque 0 N m" in line.group(0), line.group(0)
    finally:
        for pid in (loop_pid, listener_pid):
            if pid and not gone(pid):
                os.kill(pid, signal.SIGKILL)
        server.stop()
    # The next server lists the cut run as interrupted, and starts a working loop.
    again = start_server(tmp_path, viser="false")
    try:
        with httpx.Client(base_url=again.url, timeout=15.0) as client:
            meta = client.get(f"/api/runs/{run_id}").json()
            assert meta["status"] == "interrupted", meta
            health = client.get("/api/health").json()
            assert health["status"] == "ok" and health["mode"] == "IDLE", health
    finally:
        again.stop()


def test_sigstop_of_the_web_tier_lets_the_run_finish_recorded_in_full(tmp_path: Path) -> None:
    duration_s = 3.0
    server = start_server(tmp_path, viser="false")
    try:
        with httpx.Client(base_url=server.url, timeout=15.0, headers=AUTH) as client:
            run_id = run(client, duration_s)
            os.kill(server.proc.pid, signal.SIGSTOP)
            try:
                time.sleep(duration_s + 0.5)  # the freeze itself is the condition under test
            finally:
                os.kill(server.proc.pid, signal.SIGCONT)
            meta = wait_run_closed(client, run_id)
            assert meta["status"] == "complete", (meta["status"], meta.get("end_reason"))
            text = client.get(f"/api/runs/{run_id}/data.csv").text
    finally:
        server.stop()
    lines = [line for line in text.splitlines() if line]
    names = [c.split(" [")[0].strip() for c in lines[0].split(",")]
    t = np.array([float(line.split(",")[names.index("t")]) for line in lines[1:]])
    # In full: every row the loop published from the run's first to its last sequence number
    # (the loop's own counters, in the run's record) is in the file, none lost meanwhile.
    assert len(t) == meta["end_seq"] - meta["start_seq"] + 1, (len(t), meta)
    assert meta["lost_samples"] == 0
    assert np.all(np.diff(t) > 0)
    # ... and it ran to its end: the loop ends a run at the first cycle with t_run >= duration.
    assert t[-1] - t[0] >= duration_s - 1e-9
