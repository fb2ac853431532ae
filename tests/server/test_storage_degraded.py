"""The lab database never blocks a request, and a bad data directory never stops the server.

Real servers (``server_harness``), real faults: another process (the ``sqlite3`` shell) holding
a write lock on ``lab.db``; ``chattr +i`` making the data directory read-only under a running
server and before one starts; a full tmpfs; a file that is not a database. Every case asserts
the fixed behaviour: requests answer while the database refuses, health and the queue say so,
the queue runs in memory and is written once storage is back, runs get 507, E-STOP, the live
stream and simulate work.

Root-only cases (chattr, mount) skip with the reason elsewhere; CI runs as root.
"""

from __future__ import annotations

import contextlib
import shutil
import sqlite3
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from server_harness import LECTURER_TOKEN, LiveServer, start_server, wait_for
from websockets.sync.client import connect

from devkit.tmpfs import mounted_tmpfs

LECT = {"Authorization": f"Bearer {LECTURER_TOKEN}"}
QUIET = {"viser": "false", "simulate_prewarm": "false", "lease_ttl_s": "600"}
SQLITE3 = shutil.which("sqlite3")


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


@contextlib.contextmanager
def server(data_dir: Path, log: Path, **settings: str) -> Iterator[LiveServer]:
    srv = start_server(data_dir, log_path=log, **{**QUIET, **settings})
    try:
        yield srv
    finally:
        code = srv.stop()
        assert code == 0, srv.tail()


@contextlib.contextmanager
def held_lock(db: Path, mode: str = "IMMEDIATE") -> Iterator[subprocess.Popen[str]]:
    """Another program (the sqlite3 shell) holds a write lock on ``db`` until the block ends."""
    if SQLITE3 is None:
        pytest.skip("the sqlite3 command-line shell is not installed")
    proc = subprocess.Popen(
        [SQLITE3, str(db)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    assert proc.stdin is not None and proc.stdout is not None
    # The lock is held once the shell answers the marker after BEGIN (an event, not a sleep);
    # it waits up to 5 s for the server's own short writes, and any error ends it (bail).
    proc.stdin.write(
        f".timeout 5000\n.bail on\nBEGIN {mode};\n"
        "INSERT INTO queue_flags(rig, paused, maintenance, message)"
        " VALUES ('elsewhere', 0, 0, '');\nSELECT 'locked';\n"
    )
    proc.stdin.flush()
    assert proc.stdout.readline().strip() == "locked"
    try:
        yield proc
    finally:
        proc.stdin.write("ROLLBACK;\n.quit\n")
        proc.stdin.flush()
        proc.wait(10)


def chattr(flag: str, *paths: Path) -> None:
    subprocess.run(["chattr", flag, *map(str, paths)], check=True, capture_output=True)


@pytest.fixture
def immutable(tmp_path: Path) -> Iterator[Any]:
    """``chattr +i`` on paths, undone afterwards; skips where chattr is not allowed."""
    probe = tmp_path / "chattr-probe"
    probe.write_text("x")
    try:
        chattr("+i", probe)
    except (OSError, subprocess.CalledProcessError) as exc:
        pytest.skip(f"chattr +i is not permitted here (needs root on ext4/xfs/tmpfs): {exc}")
    chattr("-i", probe)
    done: list[Path] = []

    def apply(*paths: Path) -> None:
        chattr("+i", *paths)
        done.extend(paths)

    def undo() -> None:
        for p in reversed(done):
            if p.exists():
                chattr("-i", p)
        done.clear()

    apply.undo = undo  # type: ignore[attr-defined]
    yield apply
    undo()


def health(url: str) -> dict[str, Any]:
    r = httpx.get(url + "/api/health", timeout=10)
    assert r.status_code == 200, r.text
    return r.json()


def saved_names(db: Path) -> list[str]:
    """The waiting list as ``lab.db`` holds it (read by sqlite3 itself, not the server)."""
    with contextlib.closing(sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=5)) as c:
        rows = c.execute("SELECT name FROM queue_entries ORDER BY position").fetchall()
    return [r[0] for r in rows]


def storage_back(url: str) -> dict[str, Any]:
    def ok() -> dict[str, Any] | None:
        s = health(url)["storage"]
        return s if s["ok"] and s["pending_writes"] == 0 else None

    # The writer retries at most every 2 s (RETRY_MAX_S); 20 s is slack for a loaded machine.
    return wait_for(ok, 20.0, "storage back and every write done")


def test_a_locked_database_blocks_no_request(tmp_path: Path) -> None:
    """Another program holds lab.db's write lock: joins, the queue, heartbeats and health
    answer (the lock is still held when they do), the queue says the database refuses, and
    once the lock goes everything joined meanwhile is in the file."""
    data = tmp_path / "data"
    with (
        server(data, tmp_path / "server.log") as srv,
        httpx.Client(base_url=srv.url, timeout=10) as http,
    ):
        holder = http.post("/api/lease", json={"name": "Holder"}).json()["token"]
        db = data / "lab.db"
        with held_lock(db) as lock:
            for name in ("Ann", "Ben", "Cat"):
                assert http.post("/api/queue", json={"name": name}).status_code == 200
            assert http.post("/api/lease/heartbeat", headers=bearer(holder)).status_code == 200
            snap = http.get("/api/queue").json()
            assert [w["name"] for w in snap["waiting"]] == ["Ann", "Ben", "Cat"]
            # The writer tried, waited its 100 ms and reports the lock (it retries).
            wait_for(lambda: http.get("/api/queue").json()["store_error"], 10, "store error")
            assert "locked" in http.get("/api/queue").json()["store_error"]
            st = health(srv.url)["storage"]
            assert st["ok"] is False and st["mode"] == "database" and st["pending_writes"] >= 1
            r = http.get("/api/sessions", headers=LECT)  # a read under a RESERVED lock works
            assert r.status_code == 200, r.text
            assert lock.poll() is None  # every answer above came while the lock was held
        storage_back(srv.url)
        assert saved_names(db) == ["Ann", "Ben", "Cat"]
        assert http.get("/api/queue").json()["store_error"] is None


def test_an_exclusive_lock_makes_the_sessions_log_say_so(tmp_path: Path) -> None:
    """With reads locked out too, ``/api/sessions`` answers 503 storage_unavailable within its
    budget (never a silent 200 []); joins still answer."""
    data = tmp_path / "data"
    with (
        server(data, tmp_path / "server.log") as srv,
        httpx.Client(base_url=srv.url, timeout=10) as http,
    ):
        http.post("/api/queue", json={"name": "Ann"})
        storage_back(srv.url)
        with held_lock(data / "lab.db", "EXCLUSIVE"):
            r = http.get("/api/sessions", headers=LECT)
            assert r.status_code == 503, r.text
            body = r.json()
            assert body["code"] == "storage_unavailable" and "locked" in body["message"]
            assert http.post("/api/queue", json={"name": "Ben"}).status_code == 200
        storage_back(srv.url)
        assert saved_names(data / "lab.db") == ["Ben"]  # Ann was offered the free rig


def test_data_dir_turning_read_only_mid_run(tmp_path: Path, immutable: Any) -> None:
    """``chattr +i`` on the data directory and lab.db while the server runs: a join does not
    kill it (SIGBUS was seen with WAL's mapped index), health says storage is not ok and runs
    are refused; once writable again the queue is written."""
    data = tmp_path / "data"
    with (
        server(data, tmp_path / "server.log") as srv,
        httpx.Client(base_url=srv.url, timeout=10) as http,
    ):
        op = http.post("/api/lease", json={"name": "Op"}).json()["token"]
        storage_back(srv.url)
        db = data / "lab.db"
        immutable(db, data)
        for name in ("Ann", "Ben"):
            assert http.post("/api/queue", json={"name": name}).status_code == 200
        wait_for(lambda: not health(srv.url)["storage"]["ok"], 10, "storage not ok")
        st = health(srv.url)["storage"]
        assert st["runs_ok"] is False and "read-only" in st["runs_error"]
        r = http.post("/api/run", json={"duration_s": 0.5}, headers=bearer(op))
        assert r.status_code == 507, r.text
        assert r.json()["code"] == "insufficient_storage"
        assert srv.proc.poll() is None
        immutable.undo()
        storage_back(srv.url)
        assert saved_names(db) == ["Ann", "Ben"]


def _degraded_checks(srv: LiveServer, http: httpx.Client) -> None:
    """What works on a server that started without storage, and what it says."""
    st = health(srv.url)["storage"]
    assert st["ok"] is False and st["mode"] == "memory", st
    assert http.get("/api/state").json()["storage"]["mode"] == "memory"
    snap = http.get("/api/queue").json()
    assert snap["store_error"] and "opening the lab database" in snap["store_error"]
    assert http.post("/api/queue", json={"name": "Ann"}).status_code == 200  # offered the rig
    assert http.post("/api/queue", json={"name": "Ben"}).status_code == 200
    assert http.get("/api/queue").json()["holder"]["name"] == "Ann"
    with connect(srv.ws_url, open_timeout=10) as ws:  # the live view
        assert '"samples"' in ws.recv(timeout=10)
    sim = http.post("/api/simulate", json={"duration_s": 0.2}, timeout=60)
    assert sim.status_code == 200, sim.text
    assert http.post("/api/lease/preempt", headers=LECT).status_code == 200  # Ann: the head
    r = http.post("/api/run", json={"duration_s": 0.5}, headers=LECT)
    assert r.status_code == 507, r.text
    assert r.json()["code"] == "insufficient_storage"
    assert http.post("/api/estop").status_code == 200
    wait_for(lambda: health(srv.url)["mode"] == "ESTOP", 10, "ESTOP")
    assert http.post("/api/reset", headers=LECT).status_code == 200
    assert [w["name"] for w in http.get("/api/queue").json()["waiting"]] == ["Ann", "Ben"]


def test_start_on_a_read_only_data_dir(tmp_path: Path, immutable: Any) -> None:
    """The data directory is immutable before the server starts (no lab.db can be made): it
    starts degraded, says so, keeps the queue in memory and refuses runs with 507; once the
    directory is writable the queue is in a new lab.db."""
    data = tmp_path / "data"
    data.mkdir()
    immutable(data)
    with (
        server(data, tmp_path / "server.log") as srv,
        httpx.Client(base_url=srv.url, timeout=10) as http,
    ):
        _degraded_checks(srv, http)
        assert "read-only" in health(srv.url)["storage"]["runs_error"]
        immutable.undo()
        storage_back(srv.url)
        assert saved_names(data / "lab.db") == ["Ann", "Ben"]


def test_start_on_a_full_disk(tmp_path: Path) -> None:
    """A data directory on a full tmpfs: the server starts degraded; once space is freed the
    queue is saved."""
    with mounted_tmpfs(tmp_path / "full", "4m") as mnt:
        filler = mnt / "filler"
        with open(filler, "wb") as f, contextlib.suppress(OSError):
            while True:
                f.write(b"\0" * 65536)  # until ENOSPC: the disk is full
        with (
            server(mnt, tmp_path / "server.log") as srv,
            httpx.Client(base_url=srv.url, timeout=10) as http,
        ):
            _degraded_checks(srv, http)
            st = health(srv.url)["storage"]
            assert st["runs_ok"] is False and "full" in st["runs_error"]
            filler.unlink()
            storage_back(srv.url)
            assert saved_names(mnt / "lab.db") == ["Ann", "Ben"]


def test_start_on_a_locked_database_merges_the_saved_queue(tmp_path: Path) -> None:
    """lab.db is locked as the server starts: it starts degraded; when the lock goes, the queue
    the previous server saved (Ann, Ben) is merged ahead of who joined meanwhile (Cy), and the
    tokens of the first server work again."""
    data = tmp_path / "data"
    with (
        server(data, tmp_path / "first.log") as srv,
        httpx.Client(base_url=srv.url, timeout=10) as http,
    ):
        http.post("/api/lease", json={"name": "Op"})  # the rig is held: joins wait
        tokens = {
            n: http.post("/api/queue", json={"name": n}).json()["token"] for n in ("Ann", "Ben")
        }
        storage_back(srv.url)
    lock = contextlib.ExitStack()
    lock.enter_context(held_lock(data / "lab.db", "EXCLUSIVE"))
    with lock, server(data, tmp_path / "second.log") as srv:
        with httpx.Client(base_url=srv.url, timeout=10) as http:
            assert health(srv.url)["storage"]["mode"] == "memory"
            assert http.post("/api/lease", json={"name": "Op2"}).status_code == 200
            assert http.post("/api/queue", json={"name": "Cy"}).status_code == 200
            lock.close()  # the other program lets go; the server runs on
            st = storage_back(srv.url)
            assert st["mode"] == "database"
            snap = http.get("/api/queue", headers=bearer(tokens["Ben"])).json()
            assert [w["name"] for w in snap["waiting"]] == ["Ann", "Ben", "Cy"]
            assert snap["you"]["position"] == 2
            assert saved_names(data / "lab.db") == ["Ann", "Ben", "Cy"]


def test_a_corrupt_database_is_moved_aside(tmp_path: Path) -> None:
    """lab.db is not a database: it is renamed (kept byte for byte), a log line says where,
    and a fresh database takes the queue."""
    data = tmp_path / "data"
    data.mkdir()
    junk = b"this is not an SQLite file\n" * 200
    (data / "lab.db").write_bytes(junk)
    log = tmp_path / "server.log"
    with server(data, log) as srv, httpx.Client(base_url=srv.url, timeout=10) as http:
        st = health(srv.url)["storage"]
        assert st["ok"] is True and st["mode"] == "database"
        aside = Path(st["moved_aside"])
        assert aside.parent == data and aside.name.startswith("lab.db.corrupt-")
        assert aside.read_bytes() == junk
        assert "moved aside to" in log.read_text() and str(aside) in log.read_text()
        http.post("/api/lease", json={"name": "Op"})
        assert http.post("/api/queue", json={"name": "Ann"}).status_code == 200
        storage_back(srv.url)
        assert saved_names(data / "lab.db") == ["Ann"]


def test_a_database_damaged_while_running_fails_the_sessions_log_loudly(tmp_path: Path) -> None:
    """lab.db is overwritten with junk under a running server: the sessions log answers 503
    storage_unavailable (it used to be 200 []), joins still answer, health says so."""
    data = tmp_path / "data"
    with (
        server(data, tmp_path / "server.log") as srv,
        httpx.Client(base_url=srv.url, timeout=10) as http,
    ):
        http.post("/api/lease", json={"name": "Op"})
        storage_back(srv.url)
        (data / "lab.db").write_bytes(b"\0junk" * 4096)
        r = http.get("/api/sessions", headers=LECT)
        assert r.status_code == 503, r.text
        assert r.json()["code"] == "storage_unavailable"
        assert http.post("/api/queue", json={"name": "Ann"}).status_code == 200
        wait_for(lambda: not health(srv.url)["storage"]["ok"], 10, "storage not ok")
