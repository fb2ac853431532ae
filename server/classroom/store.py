"""Where the queue keeps what must survive a restart: the ``QueueStore`` contract, its records,
and ``MemoryStore`` (a process-lifetime store for a lab without a database, and for tests).

The queue calls the store inside its own lock, so a store needs no locking of its own beyond
what its backend wants. Times are wall-clock seconds since the epoch.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import Any, Protocol

__all__ = [
    "QueueStore",
    "MemoryStore",
    "QueueSnapshot",
    "WaitingRecord",
    "BlockRecord",
    "SessionRecord",
]


@dataclass(frozen=True)
class WaitingRecord:
    name: str
    digest: str  # SHA-256 hex of the entry's token (never the token)
    joined_at: float  # [s]


@dataclass(frozen=True)
class BlockRecord:
    key: str  # "name:<name key>" or "token:<digest>"
    until: float  # [s]


@dataclass
class QueueSnapshot:
    waiting: list[WaitingRecord] = field(default_factory=list)
    paused: bool = False
    maintenance: bool = False
    message: str = ""
    blocks: list[BlockRecord] = field(default_factory=list)


@dataclass
class SessionRecord:
    """One slot of the sessions log."""

    id: int
    name: str
    lecturer: bool
    offered_at: float  # [s]
    started_at: float | None = None  # [s] confirmed (None: never operated)
    ended_at: float | None = None  # [s] None while in progress
    ended: str | None = None  # expired/left/skipped/preempted/revoked/released/interrupted
    detail: str | None = None
    runs: list[dict[str, Any]] = field(default_factory=list)  # {"id", "operator", "at"}

    def to_json(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "name": self.name,
            "role": "lecturer" if self.lecturer else "student",
            "offered_at": self.offered_at,
            "from": self.started_at if self.started_at is not None else self.offered_at,
            "to": self.ended_at,
            "confirmed": self.started_at is not None,
            "ended": self.ended,
            "detail": self.detail,
            "runs": [dict(r) for r in self.runs],
        }


class QueueStore(Protocol):
    def load(self, now: float) -> QueueSnapshot:
        """The saved queue; sessions left open (a crash) are closed as ``interrupted``."""
        ...

    def save_queue(self, snapshot: QueueSnapshot) -> None: ...

    def open_session(self, name: str, lecturer: bool, at: float) -> int: ...

    def start_session(self, session_id: int, at: float) -> None: ...

    def end_session(self, session_id: int, at: float, reason: str, detail: str) -> None: ...

    def add_run(self, session_id: int, run_id: int, operator: str | None, at: float) -> None: ...

    def sessions(
        self, since: float | None = None, until: float | None = None
    ) -> list[SessionRecord]:
        """Sessions offered in [since, until), oldest first."""
        ...


class MemoryStore:
    """A ``QueueStore`` in memory (lost with the process)."""

    def __init__(self) -> None:
        self._queue = QueueSnapshot()
        self._sessions: dict[int, SessionRecord] = {}
        self._ids = itertools.count(1)

    def load(self, now: float) -> QueueSnapshot:
        for rec in self._sessions.values():
            if rec.ended_at is None:
                rec.ended_at, rec.ended, rec.detail = now, "interrupted", "server restarted"
        return self._queue

    def save_queue(self, snapshot: QueueSnapshot) -> None:
        self._queue = snapshot

    def open_session(self, name: str, lecturer: bool, at: float) -> int:
        sid = next(self._ids)
        self._sessions[sid] = SessionRecord(sid, name, lecturer, at)
        return sid

    def start_session(self, session_id: int, at: float) -> None:
        self._sessions[session_id].started_at = at

    def end_session(self, session_id: int, at: float, reason: str, detail: str) -> None:
        rec = self._sessions[session_id]
        rec.ended_at, rec.ended, rec.detail = at, reason, detail

    def add_run(self, session_id: int, run_id: int, operator: str | None, at: float) -> None:
        self._sessions[session_id].runs.append({"id": run_id, "operator": operator, "at": at})

    def sessions(
        self, since: float | None = None, until: float | None = None
    ) -> list[SessionRecord]:
        return [
            r
            for r in self._sessions.values()
            if (since is None or r.offered_at >= since) and (until is None or r.offered_at < until)
        ]
