"""``BackgroundStore``: the queue's state lives in memory; one writer thread persists it behind.

The queue calls its store inside its own lock, on request threads and the slot timer, so no
call here ever waits on the database: ``save_queue`` keeps the newest snapshot, the session
calls append to an ordered list of pending writes, and the ``flexlab-db`` thread writes them
with the database's short lock wait (``server.db.BUSY_TIMEOUT_S``), retrying with a growing
pause while the database refuses (locked by another program, read-only, full, gone).

A database that cannot be opened at start (read-only, full, locked, unreachable) leaves the
store *degraded*: the queue starts empty in memory, and once the database answers, the queue
it had saved is merged in (``on_restored``) and everything pending is written. A damaged file
(``malformed``, ``not a database``) is moved aside, kept, and a fresh one is made.

``status()`` is what ``GET /api/health`` shows as ``storage``; ``error`` is the queue's
``store_error``. Sessions opened here get local ids; the writer maps them to database rows.
"""

from __future__ import annotations

import collections
import itertools
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from sqlalchemy import Engine
from sqlalchemy.exc import DatabaseError, OperationalError, SQLAlchemyError

from ..db import check_integrity, is_corrupt, make_engine, migrate, move_aside, sqlite_path
from ..errors import LabError
from .sql_store import SqlStore
from .store import QueueSnapshot, SessionRecord

__all__ = ["BackgroundStore", "StorageUnavailable"]

log = logging.getLogger("flexlab.classroom")

#: Errors of the storage itself (retried); any other database error drops the one write.
_STORAGE_ERRORS = (OperationalError, DatabaseError, OSError)
MAX_PENDING = 10_000  # writes kept while the database is away (a class makes tens an hour)
RETRY_MIN_S, RETRY_MAX_S = 0.1, 2.0  # [s] pause between attempts while the database refuses
READ_BUDGET_S = 1.0  # [s] a sessions-log read tries this long, then answers 503


class StorageUnavailable(LabError):
    """The lab database cannot answer a read now (503 ``storage_unavailable``)."""

    def __init__(self, message: str) -> None:
        super().__init__(503, "storage_unavailable", message, None)


@dataclass
class _Op:
    kind: str  # open / start / end / run
    local_id: int
    args: tuple[Any, ...]


class BackgroundStore:
    """A ``QueueStore`` whose writes never wait (see the module docstring). Thread-safe."""

    def __init__(
        self,
        url: str,
        rig: str = "default",
        *,
        clock: Callable[[], float] = time.time,
        start: bool = True,
    ) -> None:
        self.url = url
        self.rig = rig
        self.clock = clock
        self.on_restored: Callable[[QueueSnapshot], None] | None = None
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._idle = threading.Condition(self._lock)
        self._ops: collections.deque[_Op] = collections.deque()
        self._snapshot: QueueSnapshot | None = None  # newest queue state not yet written
        self._snap_seq = 0  # queue states handed over ...
        self._snap_done = 0  # ... and the newest one written (older ones are superseded)
        self._ops_queued = 0
        self._ops_done = 0
        self._ids = itertools.count(1)
        self._db_ids: dict[int, int] = {}  # local session id -> database row id
        self.dropped = 0
        self.error: str | None = None
        self.error_since: float | None = None
        self.moved_aside: str | None = None
        self.engine: Engine | None = None
        self.inner: SqlStore | None = None
        self._loaded: QueueSnapshot | None = None
        self._open(first=True)
        self._thread = threading.Thread(target=self._main, name="flexlab-db", daemon=True)
        if start:
            self.start()

    def start(self) -> None:
        """Start the writer (after ``on_restored`` is set: a degraded start may recover at
        its first attempt)."""
        if not self._thread.is_alive():
            self._thread.start()

    # --- opening -------------------------------------------------------------------------
    def _open(self, *, first: bool) -> bool:
        """Open, check and migrate the database and load this rig's queue; False if it
        refused (the store stays degraded and tries again later)."""
        for attempt in range(2):
            engine = None
            try:
                engine = make_engine(self.url)
                check_integrity(engine)
                migrate(engine)
                inner = SqlStore(engine, self.rig)
                loaded = inner.load(self.clock())
            except _STORAGE_ERRORS as exc:
                if engine is not None:
                    engine.dispose()
                path = sqlite_path(self.url)
                if attempt == 0 and path is not None and path.exists() and is_corrupt(exc):
                    try:
                        aside = move_aside(path, self.clock())
                    except OSError as move_exc:
                        self._failed("opening the lab database (damaged, cannot move)", move_exc)
                        return False
                    self.moved_aside = str(aside)
                    log.error(
                        "lab database %s is damaged (%s): moved aside to %s (kept); "
                        "starting a fresh one",
                        path,
                        getattr(exc, "orig", exc),
                        aside,
                    )
                    continue
                self._failed("opening the lab database", exc)
                if first:
                    log.error(
                        "lab database %s: %s; running DEGRADED: the queue is kept in memory "
                        "and saved once the database answers",
                        self.url,
                        getattr(exc, "orig", exc),
                    )
                return False
            self.engine, self.inner = engine, inner
            if first:
                self._loaded = loaded
            else:
                self._ok()
                if self.on_restored is not None:
                    self.on_restored(loaded)
            return True
        return False

    @property
    def degraded(self) -> bool:
        return self.inner is None

    # --- status --------------------------------------------------------------------------
    def _failed(self, what: str, exc: BaseException) -> None:
        text = f"{what}: {getattr(exc, 'orig', None) or exc}"[:300]
        if self.error is None:
            self.error_since = self.clock()
            if self.inner is not None:
                log.error("lab database: %s; the queue goes on in memory", text)
        self.error = text

    def _ok(self) -> None:
        if self.error is not None:
            log.warning("lab database: writing again")
        self.error = None
        self.error_since = None

    def status(self) -> dict[str, Any]:
        """The storage as health shows it (never waits)."""
        with self._lock:  # by the counters: a write in flight is still pending
            pending = len(self._ops) + (self._snap_seq > self._snap_done)
        return {
            "ok": self.error is None,
            "mode": "memory" if self.degraded else "database",
            "error": self.error,
            "since": self.error_since,
            "pending_writes": pending,
            "dropped_writes": self.dropped,
            "moved_aside": self.moved_aside,
        }

    # --- the QueueStore contract (never waits on the database) ---------------------------
    def load(self, now: float) -> QueueSnapshot:
        loaded, self._loaded = self._loaded, None
        return loaded if loaded is not None else QueueSnapshot()

    def save_queue(self, snapshot: QueueSnapshot) -> None:
        with self._lock:
            self._snapshot = snapshot
            self._snap_seq += 1
        self._wake.set()

    def _push(self, op: _Op) -> None:
        with self._lock:
            if len(self._ops) >= MAX_PENDING:
                self._ops.popleft()
                self.dropped += 1
            self._ops.append(op)
            self._ops_queued += 1
        self._wake.set()

    def open_session(self, name: str, lecturer: bool, at: float) -> int:
        sid = next(self._ids)
        self._push(_Op("open", sid, (name, lecturer, at)))
        return sid

    def start_session(self, session_id: int, at: float) -> None:
        self._push(_Op("start", session_id, (at,)))

    def end_session(self, session_id: int, at: float, reason: str, detail: str) -> None:
        self._push(_Op("end", session_id, (at, reason, detail)))

    def add_run(self, session_id: int, run_id: int, operator: str | None, at: float) -> None:
        self._push(_Op("run", session_id, (run_id, operator, at)))

    def sessions(
        self, since: float | None = None, until: float | None = None
    ) -> list[SessionRecord]:
        """The sessions log from the database (after the writes queued so far, if they go
        through within the budget); raises ``StorageUnavailable`` when it cannot be read.
        Called on a request's worker thread, never the event loop."""
        deadline = time.monotonic() + READ_BUDGET_S
        self.flush(READ_BUDGET_S / 2)
        pause = RETRY_MIN_S / 2
        while True:
            inner = self.inner
            if inner is None:
                raise StorageUnavailable(
                    f"the sessions log cannot be read: {self.error or 'no database'}"
                )
            try:
                return inner.sessions(since, until)
            except _STORAGE_ERRORS as exc:
                if time.monotonic() + pause > deadline:
                    why = getattr(exc, "orig", None) or exc
                    raise StorageUnavailable(
                        f"the sessions log cannot be read now ({why}); try again"
                    ) from None
                time.sleep(pause)  # a lock held by another program: try again shortly
                pause = min(pause * 2, RETRY_MAX_S)

    def flush(self, timeout_s: float = 5.0) -> bool:
        """Wait (bounded) until every write queued so far is done; True if they were."""
        with self._lock:
            ops, snap = self._ops_queued, self._snap_seq
            end = time.monotonic() + timeout_s
            while self._ops_done + self.dropped < ops or self._snap_done < snap:
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._idle.wait(left)
            return True

    # --- the writer thread ---------------------------------------------------------------
    def close(self, timeout_s: float = 2.0) -> None:
        """Write what is pending (bounded), then stop the writer and close the database."""
        self.flush(timeout_s)
        self._stop.set()
        self._wake.set()
        if self._thread.is_alive():
            self._thread.join(timeout_s)
        if self.engine is not None:
            self.engine.dispose()

    def _main(self) -> None:
        pause = RETRY_MIN_S
        while not self._stop.is_set():
            self._wake.clear()
            try:
                ok = self._write_pending()
            except Exception:  # noqa: BLE001 - the writer outlives any one failure
                log.exception("lab database writer step failed")
                ok = False
            if ok:
                pause = RETRY_MIN_S
                self._wake.wait()
            else:  # the database refused: try again after a pause that grows to RETRY_MAX_S
                self._stop.wait(pause)
                pause = min(pause * 2, RETRY_MAX_S)

    def _write_pending(self) -> bool:
        """Write everything pending; False when the database refused (try again later)."""
        if self.inner is None and not self._open(first=False):
            return False
        inner = self.inner
        assert inner is not None
        while True:
            with self._lock:
                snap, self._snapshot = self._snapshot, None
                seq = self._snap_seq
                op = self._ops[0] if self._ops else None
            if snap is None and op is None:
                self._ok()
                return True
            if snap is not None:
                try:
                    inner.save_queue(snap)
                except _STORAGE_ERRORS as exc:
                    with self._lock:
                        if self._snapshot is None:
                            self._snapshot = snap  # not written: keep it (a newer one wins)
                    self._failed("saving the queue", exc)
                    return False
                self._ok()  # before waking flush(): a write went through, the error is past
                with self._lock:
                    self._snap_done = max(self._snap_done, seq)
                    self._idle.notify_all()
            if op is not None:
                try:
                    self._apply(inner, op)
                except _STORAGE_ERRORS as exc:
                    self._failed(f"writing the sessions log ({op.kind})", exc)
                    return False
                except SQLAlchemyError as exc:  # a write the database will never take
                    log.error("lab database: dropped a %s write: %s", op.kind, exc)
                else:
                    self._ok()
                with self._lock:
                    if self._ops and self._ops[0] is op:
                        self._ops.popleft()
                        self._ops_done += 1
                    self._idle.notify_all()

    def _apply(self, inner: SqlStore, op: _Op) -> None:
        if op.kind == "open":
            self._db_ids[op.local_id] = inner.open_session(*op.args)
            return
        db_id = self._db_ids.get(op.local_id)
        if db_id is None:
            return  # its opening was dropped (MAX_PENDING): nothing to attach it to
        if op.kind == "start":
            inner.start_session(db_id, *op.args)
        elif op.kind == "end":
            inner.end_session(db_id, *op.args)
        elif op.kind == "run":
            inner.add_run(db_id, *op.args)
