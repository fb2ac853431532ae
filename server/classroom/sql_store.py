"""``SqlStore``: the queue's ``QueueStore`` in the lab database (``server.db``), and
``GuardedStore``, which keeps the queue running when that database fails.

Each call is one short transaction. The waiting list is rewritten whole on a change (a class is
tens of rows, and a rewrite keeps positions dense whatever the move).
"""

from __future__ import annotations

import itertools
import logging
from collections import defaultdict
from typing import Any

from sqlalchemy import Engine, delete, select, update
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session

from ..db import BlockRow, QueueEntryRow, QueueFlagsRow, SessionRow, SessionRunRow
from .store import BlockRecord, QueueSnapshot, SessionRecord, WaitingRecord

__all__ = ["SqlStore", "GuardedStore"]

log = logging.getLogger("flexlab.classroom")
_DB_ERRORS = (SQLAlchemyError, OSError)


class SqlStore:
    """The queue of rig ``rig`` in the database behind ``engine`` (already migrated)."""

    def __init__(self, engine: Engine, rig: str = "default") -> None:
        self.engine = engine
        self.rig = rig

    def load(self, now: float) -> QueueSnapshot:
        with Session(self.engine) as db, db.begin():
            db.execute(
                update(SessionRow)
                .where(SessionRow.rig == self.rig, SessionRow.ended_at.is_(None))
                .values(ended_at=now, end_reason="interrupted", detail="server restarted")
            )
            entries = db.scalars(
                select(QueueEntryRow)
                .where(QueueEntryRow.rig == self.rig)
                .order_by(QueueEntryRow.position)
            ).all()
            flags = db.get(QueueFlagsRow, self.rig)
            blocks = db.scalars(select(BlockRow).where(BlockRow.rig == self.rig)).all()
            return QueueSnapshot(
                waiting=[WaitingRecord(e.name, e.token_sha256, e.joined_at) for e in entries],
                paused=bool(flags.paused) if flags else False,
                maintenance=bool(flags.maintenance) if flags else False,
                message=flags.message if flags else "",
                blocks=[BlockRecord(b.key, b.until) for b in blocks],
            )

    def save_queue(self, snapshot: QueueSnapshot) -> None:
        with Session(self.engine) as db, db.begin():
            db.execute(delete(QueueEntryRow).where(QueueEntryRow.rig == self.rig))
            db.add_all(
                QueueEntryRow(
                    rig=self.rig,
                    position=i + 1,
                    name=w.name,
                    token_sha256=w.digest,
                    joined_at=w.joined_at,
                )
                for i, w in enumerate(snapshot.waiting)
            )
            db.execute(delete(BlockRow).where(BlockRow.rig == self.rig))
            db.add_all(BlockRow(rig=self.rig, key=b.key, until=b.until) for b in snapshot.blocks)
            flags = db.get(QueueFlagsRow, self.rig)
            if flags is None:
                flags = QueueFlagsRow(rig=self.rig)
                db.add(flags)
            flags.paused = snapshot.paused
            flags.maintenance = snapshot.maintenance
            flags.message = snapshot.message

    def open_session(self, name: str, lecturer: bool, at: float) -> int:
        with Session(self.engine) as db, db.begin():
            row = SessionRow(rig=self.rig, name=name, lecturer=lecturer, offered_at=at)
            db.add(row)
            db.flush()
            return int(row.id)

    def start_session(self, session_id: int, at: float) -> None:
        with Session(self.engine) as db, db.begin():
            db.execute(update(SessionRow).where(SessionRow.id == session_id).values(started_at=at))

    def end_session(self, session_id: int, at: float, reason: str, detail: str) -> None:
        with Session(self.engine) as db, db.begin():
            db.execute(
                update(SessionRow)
                .where(SessionRow.id == session_id)
                .values(ended_at=at, end_reason=reason, detail=detail[:200])
            )

    def add_run(self, session_id: int, run_id: int, operator: str | None, at: float) -> None:
        with Session(self.engine) as db, db.begin():
            db.add(
                SessionRunRow(
                    session_id=session_id, run_id=run_id, operator=operator, started_at=at
                )
            )

    def sessions(
        self, since: float | None = None, until: float | None = None
    ) -> list[SessionRecord]:
        with Session(self.engine) as db:
            q = select(SessionRow).where(SessionRow.rig == self.rig)
            if since is not None:
                q = q.where(SessionRow.offered_at >= since)
            if until is not None:
                q = q.where(SessionRow.offered_at < until)
            rows = db.scalars(q.order_by(SessionRow.offered_at, SessionRow.id)).all()
            runs: dict[int, list[dict[str, object]]] = defaultdict(list)
            ids = [r.id for r in rows]
            if ids:
                for run in db.scalars(
                    select(SessionRunRow)
                    .where(SessionRunRow.session_id.in_(ids))
                    .order_by(SessionRunRow.id)
                ):
                    runs[run.session_id].append(
                        {"id": run.run_id, "operator": run.operator, "at": run.started_at}
                    )
            return [
                SessionRecord(
                    r.id,
                    r.name,
                    bool(r.lecturer),
                    r.offered_at,
                    r.started_at,
                    r.ended_at,
                    r.end_reason,
                    r.detail,
                    runs[r.id],
                )
                for r in rows
            ]


class GuardedStore:
    """A store whose failures never fail the queue: a database that goes away (disk full, a
    server down) is logged once and reported (``error``), and the queue runs on in memory.

    Sessions opened while failing get negative ids (never written); the sessions log then
    lacks them, which the snapshot says.
    """

    def __init__(self, inner: SqlStore) -> None:
        self.inner = inner
        self.error: str | None = None
        self._fake_ids = itertools.count(-1, -1)

    def _failed(self, what: str, exc: Exception) -> None:
        if self.error is None:
            log.error("lab database: %s failed (%s); the queue goes on in memory", what, exc)
        self.error = f"{what}: {type(exc).__name__}"

    def _ok(self) -> None:
        if self.error is not None:
            log.warning("lab database: writing again")
        self.error = None

    def load(self, now: float) -> QueueSnapshot:
        return self.inner.load(now)  # at start: a database that cannot load is fatal

    def save_queue(self, snapshot: QueueSnapshot) -> None:
        try:
            self.inner.save_queue(snapshot)
            self._ok()
        except _DB_ERRORS as exc:
            self._failed("saving the queue", exc)

    def open_session(self, name: str, lecturer: bool, at: float) -> int:
        try:
            sid = self.inner.open_session(name, lecturer, at)
            self._ok()
            return sid
        except _DB_ERRORS as exc:
            self._failed("opening a session", exc)
            return next(self._fake_ids)

    def start_session(self, session_id: int, at: float) -> None:
        self._write("starting a session", session_id, self.inner.start_session, session_id, at)

    def end_session(self, session_id: int, at: float, reason: str, detail: str) -> None:
        self._write(
            "ending a session", session_id, self.inner.end_session, session_id, at, reason, detail
        )

    def add_run(self, session_id: int, run_id: int, operator: str | None, at: float) -> None:
        self._write(
            "filing a run", session_id, self.inner.add_run, session_id, run_id, operator, at
        )

    def _write(self, what: str, session_id: int, fn: Any, *args: Any) -> None:
        if session_id < 0:
            return  # a session the database never had
        try:
            fn(*args)
            self._ok()
        except _DB_ERRORS as exc:
            self._failed(what, exc)

    def sessions(
        self, since: float | None = None, until: float | None = None
    ) -> list[SessionRecord]:
        try:
            return self.inner.sessions(since, until)
        except _DB_ERRORS as exc:
            self._failed("reading the sessions log", exc)
            return []
