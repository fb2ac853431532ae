"""The lab's database: SQLAlchemy 2 engine and models, migrated by Alembic on start-up.

SQLite at ``<data_dir>/lab.db`` by default; any SQLAlchemy URL (``FLEXLAB_DATABASE_URL``, e.g.
``postgresql+psycopg://...``) points the same code at another server. The SQL stays portable:
plain integer/float/string/boolean columns, times as float seconds since the epoch, and every
row carries ``rig`` so several rigs can share one database.

Migrations live in ``server/migrations`` (shipped in the package) and are applied with
Alembic's command API — no ``alembic.ini`` is needed: ``migrate(engine)``.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

from sqlalchemy import (
    Boolean,
    Engine,
    Float,
    ForeignKey,
    Integer,
    String,
    create_engine,
    event,
)
from sqlalchemy.exc import DatabaseError
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

__all__ = [
    "Base",
    "QueueEntryRow",
    "QueueFlagsRow",
    "BlockRow",
    "SessionRow",
    "SessionRunRow",
    "default_url",
    "make_engine",
    "check_integrity",
    "is_corrupt",
    "move_aside",
    "sqlite_path",
    "BUSY_TIMEOUT_S",
    "migrate",
    "MIGRATIONS_DIR",
]

MIGRATIONS_DIR = Path(__file__).resolve().parent / "migrations"


class Base(DeclarativeBase):
    pass


class QueueEntryRow(Base):
    """One place in a rig's waiting list (``position`` 1 = next)."""

    __tablename__ = "queue_entries"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    rig: Mapped[str] = mapped_column(String(64), index=True)
    position: Mapped[int] = mapped_column(Integer)
    name: Mapped[str] = mapped_column(String(64))
    token_sha256: Mapped[str] = mapped_column(String(64))
    joined_at: Mapped[float] = mapped_column(Float)


class QueueFlagsRow(Base):
    """A rig's queue switches."""

    __tablename__ = "queue_flags"
    rig: Mapped[str] = mapped_column(String(64), primary_key=True)
    paused: Mapped[bool] = mapped_column(Boolean, default=False)
    maintenance: Mapped[bool] = mapped_column(Boolean, default=False)
    message: Mapped[str] = mapped_column(String(500), default="")


class BlockRow(Base):
    """Someone the lecturer removed, who may not rejoin before ``until``."""

    __tablename__ = "rejoin_blocks"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    rig: Mapped[str] = mapped_column(String(64), index=True)
    key: Mapped[str] = mapped_column(String(80))
    until: Mapped[float] = mapped_column(Float)


class SessionRow(Base):
    """One slot: offered, maybe confirmed, ended with a reason."""

    __tablename__ = "sessions"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    rig: Mapped[str] = mapped_column(String(64), index=True)
    name: Mapped[str] = mapped_column(String(64))
    lecturer: Mapped[bool] = mapped_column(Boolean, default=False)
    offered_at: Mapped[float] = mapped_column(Float, index=True)
    started_at: Mapped[float | None] = mapped_column(Float, nullable=True)
    ended_at: Mapped[float | None] = mapped_column(Float, nullable=True)
    end_reason: Mapped[str | None] = mapped_column(String(16), nullable=True)
    detail: Mapped[str | None] = mapped_column(String(200), nullable=True)


class SessionRunRow(Base):
    """A run started during a session (the run's own record is in the run index)."""

    __tablename__ = "session_runs"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    session_id: Mapped[int] = mapped_column(ForeignKey("sessions.id"), index=True)
    run_id: Mapped[int] = mapped_column(Integer)
    operator: Mapped[str | None] = mapped_column(String(64), nullable=True)
    started_at: Mapped[float] = mapped_column(Float)


def default_url(data_dir: Path) -> str:
    """``sqlite:///<data_dir>/lab.db`` (absolute path)."""
    return f"sqlite:///{(Path(data_dir) / 'lab.db').resolve()}"


#: [s] the longest any statement waits for another program's lock on the database: then it
#: fails, and the queue's writer thread retries (no request ever waits on the database).
BUSY_TIMEOUT_S = 0.1


def sqlite_path(url: str) -> Path | None:
    """The file behind a ``sqlite:///`` URL (None: another database, or in memory)."""
    if url.startswith("sqlite:///") and url != "sqlite:///:memory:":
        return Path(url.removeprefix("sqlite:///"))
    return None


def make_engine(url: str) -> Engine:
    """An engine for ``url``.

    SQLite waits at most ``BUSY_TIMEOUT_S`` for a lock and keeps a rollback journal
    (``journal_mode=DELETE``) with memory mapping off: WAL's shared-memory index is a mapped
    file, and a data directory that turns read-only or full under it kills the process with
    SIGBUS at the next page it touches. The queue writes a few rows a minute, so WAL's
    concurrency buys nothing here.
    """
    if url.startswith("sqlite"):
        path = sqlite_path(url)
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(
            url, connect_args={"check_same_thread": False, "timeout": BUSY_TIMEOUT_S}
        )

        @event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_conn, _record) -> None:  # type: ignore[no-untyped-def]
            cur = dbapi_conn.cursor()
            cur.execute(f"PRAGMA busy_timeout={int(BUSY_TIMEOUT_S * 1000)}")
            cur.execute("PRAGMA mmap_size=0")
            mode = cur.execute("PRAGMA journal_mode").fetchone()
            if mode and str(mode[0]).lower() != "delete":
                cur.execute("PRAGMA journal_mode=DELETE")  # an older lab.db was in WAL
            cur.execute("PRAGMA foreign_keys=ON")
            cur.close()

        return engine
    return create_engine(url, pool_pre_ping=True, pool_timeout=BUSY_TIMEOUT_S * 10)


def check_integrity(engine: Engine) -> None:
    """Raise ``sqlalchemy.exc.DatabaseError`` when SQLite finds the file damaged."""
    if engine.dialect.name != "sqlite":
        return
    with engine.connect() as conn:
        rows = [str(r[0]) for r in conn.exec_driver_sql("PRAGMA quick_check").fetchall()]
    if rows != ["ok"]:
        raise DatabaseError("PRAGMA quick_check", None, Exception("; ".join(rows[:3])))


def is_corrupt(exc: BaseException) -> bool:
    """A database file that is damaged or not a database at all (never a lock or a full disk)."""
    text = str(getattr(exc, "orig", None) or exc).lower()
    return any(m in text for m in ("malformed", "not a database", "quick_check"))


def move_aside(path: Path, now: float) -> Path:
    """Rename a damaged database file (and its journal) out of the way; returns the new name.
    Kept, never deleted: someone may want to recover rows from it."""
    stamp = time.strftime("%Y%m%dT%H%M%S", time.localtime(now))
    target = path.with_name(f"{path.name}.corrupt-{stamp}")
    n = 1
    while target.exists():
        n += 1
        target = path.with_name(f"{path.name}.corrupt-{stamp}-{n}")
    os.replace(path, target)
    for suffix in ("-journal", "-wal", "-shm"):
        side = path.with_name(path.name + suffix)
        if side.exists():
            os.replace(side, target.with_name(target.name + suffix))
    return target


def migrate(engine: Engine, revision: str = "head") -> None:
    """Bring the schema to ``revision`` with Alembic (idempotent; run at every start)."""
    from alembic import command
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    cfg.set_main_option("sqlalchemy.url", engine.url.render_as_string(hide_password=False))
    with engine.begin() as connection:
        cfg.attributes["connection"] = connection
        command.upgrade(cfg, revision)
