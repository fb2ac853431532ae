"""Two real servers on one machine (issue 14 item 9): their loops never share a CPU.

Each ``flexlab serve`` claims a CPU for its loop process with a lock file per CPU (the kernel
drops the lock when the holder exits). Two servers started here share one lock directory (a
temporary one, so that a server running elsewhere on this machine cannot take part). On a
2-core machine only CPU 1 is ever given to a loop (CPU 0 keeps the servers' own threads), so
the second server runs its loop best-effort (on the CPUs no loop holds, never beside the first
loop) and says whose loop holds the CPU; on a larger machine both are pinned, to different
CPUs. ``GET /api/health`` reports the isolation in force. Either way both run a step at the
same time to the end, with no fault, and a server started after the first stopped gets the
freed CPU.
"""

from __future__ import annotations

from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import pytest
from server_harness import LiveServer, start_server, wait_run_closed

from devkit.cpus import MACHINE_CPUS

STEP = {"kind": "step", "amplitude": 0.5}


def _start(directory: Path, lock_dir: Path) -> LiveServer:
    return start_server(directory, cpu_lock_dir=str(lock_dir), viser="false", lease_ttl_s="600")


@pytest.fixture(scope="module")
def lock_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("cpu-locks")


@pytest.fixture(scope="module")
def servers(tmp_path_factory: pytest.TempPathFactory, lock_dir: Path) -> Iterator[list[LiveServer]]:
    started = [_start(tmp_path_factory.mktemp(f"server{i}"), lock_dir) for i in range(2)]
    yield started
    for live in started:
        assert live.stop() == 0, live.tail()


def _health(live: LiveServer) -> dict:
    return httpx.get(f"{live.url}/api/health", timeout=10.0).json()


def _step(live: LiveServer) -> dict:
    with httpx.Client(base_url=live.url, timeout=30.0) as client:
        r = client.post("/api/lease", json={"name": f"two servers {live.port}"})
        assert r.status_code == 200, r.text
        client.headers["Authorization"] = f"Bearer {r.json()['token']}"
        assert client.put("/api/reference", json=STEP).status_code == 200
        r = client.post("/api/run", json={"duration_s": 1.5, "home": False})
        assert r.status_code == 200, (r.text, live.tail())
        return wait_run_closed(client, r.json()["run_id"], timeout=60.0)


def test_the_two_loops_are_never_pinned_to_the_same_cpu(servers: list[LiveServer]) -> None:
    first, second = (_health(live) for live in servers)
    loop_cpus = len(MACHINE_CPUS) - 1  # CPU 0 is never given to a loop
    if loop_cpus >= 2:
        assert first["loop_cpu"] is not None and second["loop_cpu"] is not None, (first, second)
        assert first["loop_cpu"] != second["loop_cpu"], (first, second)
    else:
        assert first["loop_cpu"] is not None, first
        assert second["loop_cpu"] is None, second
        # The note names the CPU and the process whose loop holds it.
        note = second["loop_cpu_note"]
        assert f"cpu {first['loop_cpu']}" in note and f"pid {servers[0].proc.pid}" in note, note
        assert "best-effort" in note, note
        # ...and the stall limit a best-effort loop on the simulated rig runs with (the
        # pinned loop keeps the shipped 5 ms).
        assert "best effort: stall limit 50 ms" in note, note
        assert "stall limit" not in first["loop_cpu_note"], first
        one, two = first["loop_isolation"], second["loop_isolation"]
        assert one["level"] == "server" and one["loop_cpus"] == [first["loop_cpu"]], one
        assert one["server_kept_off"] == [first["loop_cpu"]], one
        assert two["level"] == "best_effort", two
        assert first["loop_cpu"] not in two["loop_cpus"], two  # never beside the first loop
        assert two["server_kept_off"] == [first["loop_cpu"]], two


def test_both_servers_run_a_step_at_the_same_time_without_a_fault(
    servers: list[LiveServer],
) -> None:
    with ThreadPoolExecutor(2) as pool:
        metas = list(pool.map(_step, servers))
    for live, meta in zip(servers, metas, strict=True):
        assert meta["end_reason"] == "run complete", (meta, live.tail())
        assert meta["faults"] == [], meta
        assert _health(live)["mode"] == "IDLE"


def test_a_server_started_after_one_stopped_gets_its_cpu(
    servers: list[LiveServer], lock_dir: Path, tmp_path: Path
) -> None:
    held = _health(servers[0])["loop_cpu"]
    assert servers[0].stop() == 0, servers[0].tail()
    third = _start(tmp_path / "third", lock_dir)
    try:
        assert _health(third)["loop_cpu"] == held
    finally:
        assert third.stop() == 0, third.tail()
