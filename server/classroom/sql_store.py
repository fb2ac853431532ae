"""``SqlStore``: the queue's ``QueueStore`` in the lab database (``server.db``), called by the
writer thread of ``server.classroom.persist.BackgroundStore`` (never by a request).

Each call is one short transaction. The waiting list is rewritten whole on a change (a class is
tens of rows, and a rewrite keeps positions dense whatever the move).
"""

from __future__ import annotations

from collections import defaultdict

from sqlalchemy import Engine, delete, select, update
from sqlalchemy.orm import Session

from ..db import BlockRow, QueueEntryRow, QueueFlagsRow, SessionRow, SessionRunRow
from .store import BlockRecord, QueueSnapshot, SessionRecord, WaitingRecord

__all__ = ["SqlStore"]


class SqlStore:
    """The queue of rig ``rig`` in the database behind ``engine`` (already migrated)."""

    def __init__(self, engine: Engine, rig: str = "default") -> None:
        self.engine = engine
        self.rig = rig
        self._blocks_written: list[BlockRecord] | None = None  # the blocks last saved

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
            if snapshot.blocks is not self._blocks_written:  # the same list: unchanged
                db.execute(delete(BlockRow).where(BlockRow.rig == self.rig))
                db.add_all(
                    BlockRow(rig=self.rig, key=b.key, until=b.until) for b in snapshot.blocks
                )
            flags = db.get(QueueFlagsRow, self.rig)
            if flags is None:
                flags = QueueFlagsRow(rig=self.rig)
                db.add(flags)
            flags.paused = snapshot.paused
            flags.maintenance = snapshot.maintenance
            flags.message = snapshot.message
        self._blocks_written = snapshot.blocks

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
