"""Truthful records when storage fails: a run cut by a full disk (a real tmpfs filled while it
records) is closed with its counters, on disk, can be replayed, and a restart keeps its
ending. Root only (mount); CI runs as root.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from server_harness import LECTURER_TOKEN, LiveServer, start_server, wait_for, wait_run_closed

from devkit.tmpfs import mounted_tmpfs

LECT = {"Authorization": f"Bearer {LECTURER_TOKEN}"}
QUIET = {"viser": "false", "simulate_prewarm": "false", "lease_ttl_s": "600"}


@pytest.fixture
def tmpfs(tmp_path: Path) -> Iterator[Path]:
    with mounted_tmpfs(tmp_path / "disk", "16m") as mnt:
        yield mnt


def fill(path: Path) -> None:
    with open(path, "wb") as f, contextlib.suppress(OSError):
        while True:
            f.write(b"\0" * 65536)  # until ENOSPC
            f.flush()


@contextlib.contextmanager
def server(data: Path, log: Path) -> Iterator[LiveServer]:
    srv = start_server(data, log_path=log, **QUIET)
    try:
        yield srv
    finally:
        assert srv.stop() == 0, srv.tail()


def test_a_run_cut_by_a_full_disk_is_closed_replayable_and_kept(
    tmp_path: Path, tmpfs: Path
) -> None:
    with (
        server(tmpfs, tmp_path / "first.log") as srv,
        httpx.Client(base_url=srv.url, timeout=30) as http,
    ):
        op = http.post("/api/lease", json={"name": "Op"}).json()["token"]
        r = http.post(
            "/api/run",
            json={"duration_s": 10.0, "home": False},
            headers={"Authorization": f"Bearer {op}"},
        )
        assert r.status_code == 200, r.text
        run_id = r.json()["run_id"]
        def recording() -> bool:
            m = http.get(f"/api/runs/{run_id}").json()
            # A run that ended before the disk filled ended for another reason: say which.
            assert m["status"] == "recording", (m["status"], m.get("end_reason"))
            return m["rows_recorded"] > 100

        wait_for(recording, 10, "rows recorded")
        fill(tmpfs / "filler")  # the disk is full while the run records
        meta = wait_run_closed(http, run_id, timeout=20)
        assert meta["status"] == "faulted", meta
        assert "No space left" in meta["end_reason"], meta["end_reason"]
        rows = meta["rows_recorded"]
        assert rows > 100 and meta["cycles_executed"] >= rows
        assert meta["samples_lost"] == meta["cycles_executed"] - rows
        # On disk too (the server's memory is not the record): read the file itself.
        on_disk = json.loads((tmpfs / f"run-{run_id:06d}" / "meta.json").read_text())
        assert (on_disk["status"], on_disk["rows_recorded"]) == ("faulted", rows)
        # It replays (it used to answer 409 "still recording" for ever).
        r = http.post("/api/replay", json={"run_id": run_id}, headers=LECT)
        assert r.status_code == 200, r.text
        http.delete("/api/replay", headers=LECT)
    # A restart on the still-full disk keeps the run's ending and counters.
    with (
        server(tmpfs, tmp_path / "second.log") as srv,
        httpx.Client(base_url=srv.url, timeout=30) as http,
    ):
        again = http.get(f"/api/runs/{run_id}").json()
        for key in ("status", "end_reason", "rows_recorded", "cycles_executed", "samples_lost"):
            assert again[key] == meta[key], key
