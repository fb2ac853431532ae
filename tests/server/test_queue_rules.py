"""The class queue's rules on a hand-driven clock: every deadline is reached by setting the
clock, so the expected times are exact (no tolerance) and nothing sleeps."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest

from server.classroom.queue import ClassQueue, QueueConfig, QueueError
from server.classroom.sql_store import SqlStore
from server.db import default_url, make_engine, migrate
from server.lease import LeaseError, LeaseManager

LECTURER = "lecturer-secret-token"
# Small round numbers make the hand-computed ETAs below easy to check.
CFG = QueueConfig(
    slot_s=100.0, confirm_s=20.0, handover_s=10.0, lease_ttl_s=5.0, rejoin_block_s=60.0
)


class Clock:
    def __init__(self, t: float = 1_000_000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def clock() -> Clock:
    return Clock()


@pytest.fixture
def q(clock: Clock) -> ClassQueue:
    return ClassQueue(CFG, lecturer_token=LECTURER, clock=clock)


def beat(q: ClassQueue, clock: Clock, token: str, until: float, every: float = 4.0) -> None:
    """Heartbeats (within the 5 s TTL) from now until ``until`` or the slot's end."""
    while clock.t < until:
        clock.t = min(clock.t + every, until)
        try:
            q.heartbeat(token)
        except LeaseError:  # the slot ended meanwhile (the tests assert how)
            clock.t = until


def ended(q: ClassQueue) -> list[tuple[str, str | None]]:
    return [(r.name, r.ended) for r in q.store.sessions()]


def test_join_offer_confirm_positions_and_etas(q: ClassQueue, clock: Clock) -> None:
    a = q.join("Alice")
    assert a["position"] == 0 and a["phase"] == "offered"  # free rig: offered at once
    b, c = q.join("Bob"), q.join("Carol")
    assert (b["position"], c["position"]) == (1, 2)
    # Alice still to confirm counts a full slot: Bob 100 + 10, Carol one slot+handover more.
    assert (b["eta_s"], c["eta_s"]) == (110.0, 220.0)
    with pytest.raises(LeaseError) as refused:
        q.operator(a["token"])
    assert refused.value.code == "forbidden" and "confirm" in refused.value.message
    clock.t += 3
    q.confirm(a["token"])
    assert q.operator(a["token"]) == "Alice"
    beat(q, clock, a["token"], clock.t + 40)
    snap = q.snapshot(c["token"])
    assert snap["holder"]["time_left_s"] == 60.0
    assert snap["holder"]["slot_ends_at"] == 1_000_003.0 + 100
    assert [w["eta_s"] for w in snap["waiting"]] == [70.0, 180.0]
    assert snap["you"] == {"role": "waiting", "name": "Carol", "position": 2, "eta_s": 180.0}
    with pytest.raises(LeaseError) as refused:
        q.operator(b["token"])
    assert "number 1" in refused.value.message


def test_slot_end_stops_homes_hands_over(q: ClassQueue, clock: Clock) -> None:
    a = q.join("Alice")
    q.confirm(a["token"])
    b = q.join("Bob")
    t_end = clock.t + CFG.slot_s
    beat(q, clock, a["token"], t_end - 0.001)
    assert q.advance() == [] and q.snapshot()["holder"]["name"] == "Alice"
    clock.t = t_end
    actions = q.advance()
    assert [(x.kind, x.home) for x in actions] == [("stop", True)]
    snap = q.snapshot()
    assert snap["holder"] is None and snap["handover"]["left_s"] == CFG.handover_s
    assert snap["waiting"][0]["eta_s"] == CFG.handover_s
    assert q.next_deadline() == t_end + CFG.handover_s
    clock.t = t_end + CFG.handover_s
    snap = q.snapshot(b["token"])
    assert snap["holder"]["name"] == "Bob" and snap["holder"]["phase"] == "offered"
    assert snap["you"]["position"] == 0
    assert ended(q) == [("Alice", "expired"), ("Bob", None)]
    rec = q.store.sessions()[0]
    assert (rec.started_at, rec.ended_at) == (t_end - CFG.slot_s, t_end)


def test_confirm_timeout_skips_without_handover(q: ClassQueue, clock: Clock) -> None:
    a = q.join("Alice")
    b = q.join("Bob")
    clock.t += CFG.confirm_s
    assert q.advance() == []  # never operated: nothing to stop, no handover gap
    assert q.snapshot()["holder"]["name"] == "Bob"
    assert ended(q)[0] == ("Alice", "skipped")
    with pytest.raises(LeaseError):
        q.confirm(a["token"])
    assert q.place(b["token"])["position"] == 0


def test_alone_the_holder_keeps_the_rig(q: ClassQueue, clock: Clock) -> None:
    token, slot = q.acquire("Solo")  # POST /api/lease on an empty queue: active at once
    start = clock.t
    beat(q, clock, token, start + 3 * CFG.slot_s + 1)
    assert q.operator(token) == "Solo"
    assert q.snapshot()["holder"]["slot_ends_at"] == start + 4 * CFG.slot_s
    # Someone joins: Solo's current slot is the last.
    b = q.join("Bob")
    assert b["eta_s"] == CFG.slot_s - 1 + CFG.handover_s
    beat(q, clock, token, start + 4 * CFG.slot_s)
    q.advance()
    assert q.snapshot()["holder"] is None


def test_lost_heartbeat_ends_the_slot(q: ClassQueue, clock: Clock) -> None:
    a = q.join("Alice")
    q.confirm(a["token"])
    t0 = clock.t
    q.join("Bob")
    clock.t = t0 + CFG.lease_ttl_s
    assert [x.home for x in q.advance()] == [True]
    rec = q.store.sessions()[0]
    assert rec.ended == "expired" and "heartbeat" in (rec.detail or "")
    assert rec.ended_at == t0 + CFG.lease_ttl_s


def test_acquire_refused_while_held_names_the_queue(q: ClassQueue) -> None:
    token, _ = q.acquire("Alice")
    with pytest.raises(LeaseError) as refused:
        q.acquire("Bob")
    assert refused.value.code == "conflict" and refused.value.holder == "Alice"
    assert "/api/queue" in refused.value.message
    again, _ = q.acquire("Alice", token)  # the holder renews
    assert again == token


def test_one_entry_per_person_and_rejoin_at_back(q: ClassQueue, clock: Clock) -> None:
    q.join("Alice")
    b = q.join("Bob")
    with pytest.raises(QueueError) as dup:
        q.join("  bob ")
    assert dup.value.status == 409
    assert q.join("Bob", b["token"])["token"] == b["token"]  # same browser: same place
    with pytest.raises(QueueError):
        q.join("Robert", b["token"])  # one entry per token too
    q.join("Carol")
    q.leave(b["token"])
    assert q.join("Bob")["position"] == 2  # at the back, after Carol


def test_lecturer_moves(q: ClassQueue, clock: Clock) -> None:
    a = q.join("Alice")
    q.confirm(a["token"])
    for n in ("Bob", "Carol", "Dan"):
        q.join(n)
    with pytest.raises(LeaseError):
        q.skip(a["token"])  # a student is no lecturer
    assert q.move(LECTURER, "dan", 1) == 1
    assert [w["name"] for w in q.snapshot()["waiting"]] == ["Dan", "Bob", "Carol"]
    q.extend(LECTURER, 50)
    assert q.snapshot()["holder"]["time_left_s"] == CFG.slot_s + 50
    q.skip(LECTURER)
    assert ended(q)[0] == ("Alice", "skipped")
    clock.t += CFG.handover_s
    assert q.snapshot()["holder"]["name"] == "Dan"
    q.remove(LECTURER, "Bob")
    with pytest.raises(QueueError) as blocked:
        q.join("Bob")
    assert blocked.value.status == 403 and blocked.value.code == "blocked"
    assert blocked.value.extra["retry_after_s"] == CFG.rejoin_block_s
    clock.t += CFG.rejoin_block_s
    assert q.join("Bob")["name"] == "Bob"


def test_pause_freezes_and_maintenance_closes(q: ClassQueue, clock: Clock) -> None:
    a = q.join("Alice")
    q.confirm(a["token"])
    q.join("Bob")
    beat(q, clock, a["token"], clock.t + 30)
    q.pause(LECTURER)
    beat(q, clock, a["token"], clock.t + 500)
    snap = q.snapshot()
    assert snap["paused"] and snap["holder"]["time_left_s"] == 70.0
    q.resume(LECTURER)
    beat(q, clock, a["token"], clock.t + 69)
    assert q.snapshot()["holder"]["time_left_s"] == 1.0
    q.set_maintenance(LECTURER, True, "new beam")
    with pytest.raises(QueueError) as closed:
        q.join("Carol")
    assert closed.value.status == 503 and "new beam" in closed.value.message
    beat(q, clock, a["token"], clock.t + 1 + CFG.handover_s)
    assert q.snapshot()["holder"] is None  # no offers under maintenance
    q.set_maintenance(LECTURER, False)
    # Maintenance took the rig from Alice and kept her at the head: she is offered first.
    assert q.snapshot()["holder"]["name"] == "Alice"


def test_preempt_and_release(q: ClassQueue, clock: Clock) -> None:
    a = q.join("Alice")
    q.confirm(a["token"])
    q.join("Bob")
    assert q.preempt(LECTURER) == "Alice"
    assert [(x.kind, x.home) for x in q.take_actions()] == [("stop", False)]
    assert [w["name"] for w in q.snapshot()["waiting"]] == ["Alice", "Bob"]
    assert q.operator(LECTURER) == "lecturer"
    with pytest.raises(LeaseError):
        q.operator(a["token"])
    clock.t += 1000  # the lecturer's hold has no clock
    assert q.snapshot()["holder"]["role"] == "lecturer"
    q.lecturer_release(LECTURER)
    assert [x.home for x in q.take_actions()] == [True]
    clock.t += CFG.handover_s
    assert q.place(a["token"])["position"] == 0  # Alice kept her place at the head
    assert ended(q) == [("Alice", "preempted"), ("lecturer", "released"), ("Alice", None)]


def test_non_ascii_tokens_compare(q: ClassQueue) -> None:
    q.acquire("Alice")
    for bad in ("é", "\u2603" * 40, "\udc80"):
        with pytest.raises(LeaseError):
            q.operator(bad)
        assert not q.is_lecturer(bad)


def test_restart_keeps_the_queue_and_interrupts_the_slot(tmp_path: Path, clock: Clock) -> None:
    engine = make_engine(default_url(tmp_path))
    migrate(engine)
    migrate(engine)  # idempotent: every start runs it
    q1 = ClassQueue(CFG, lecturer_token=LECTURER, clock=clock, store=SqlStore(engine))
    a = q1.join("Alice")
    q1.confirm(a["token"])
    q1.note_run(7, "Alice")
    tokens = {n: q1.join(n)["token"] for n in ("Bob", "Carol", "Dan")}
    q1.move(LECTURER, "Dan", 1)
    q1.remove(LECTURER, "Carol")
    engine.dispose()
    clock.t += 5
    # A new process: the same database.
    engine = make_engine(default_url(tmp_path))
    migrate(engine)
    q2 = ClassQueue(CFG, lecturer_token=LECTURER, clock=clock, store=SqlStore(engine))
    recs = q2.store.sessions()
    assert (recs[0].name, recs[0].ended, recs[0].runs[0]["id"]) == ("Alice", "interrupted", 7)
    snap = q2.snapshot(tokens["Bob"])
    assert snap["holder"]["name"] == "Dan" and snap["holder"]["phase"] == "offered"
    assert snap["you"]["position"] == 1  # Bob's token still works after the restart
    with pytest.raises(QueueError) as blocked:
        q2.join("Carol")
    assert blocked.value.code == "blocked"


def test_a_class_of_thirty_for_an_hour(q: ClassQueue, clock: Clock) -> None:
    """30 students join in order; each confirms at once, runs, heartbeats, and the slot ends
    by time. The lecturer moves one student up. One hour of virtual time: 30 x (100 + 10) s
    = 3300 s. Every slot is in the log, in the order the queue promised."""
    start = clock.t
    tokens = {f"s{i:02d}": q.join(f"s{i:02d}")["token"] for i in range(30)}
    q.move(LECTURER, "s29", 1)  # s00 is already offered; s29 goes next
    order = ["s00", "s29"] + [f"s{i:02d}" for i in range(1, 29)]
    served: list[str] = []
    while len(served) < 30:
        slot = q.holder()
        if slot is None:  # a handover gap: to its end
            deadline = q.next_deadline()
            if deadline is None:
                break
            clock.t = deadline
            continue
        served.append(slot.name)
        q.confirm(tokens[slot.name])
        q.note_run(len(served), slot.name)
        beat(q, clock, tokens[slot.name], clock.t + CFG.slot_s)
        assert [a.home for a in q.advance()] in ([True], [])
    assert served == order
    assert clock.t == start + 30 * CFG.slot_s + 29 * CFG.handover_s  # confirms were prompt
    beat(q, clock, tokens["s28"], start + 3600)
    log = q.store.sessions()
    assert [r.name for r in log] == order
    assert all(r.ended == "expired" and r.detail == "slot time is up" for r in log[:-1])
    assert [r.runs[0]["id"] for r in log] == list(range(1, 31))
    gaps = [b.started_at - a.ended_at for a, b in zip(log[:-1], log[1:], strict=True)]
    assert gaps == [CFG.handover_s] * 29
    # The last one alone: nobody waits, so their slot is renewed instead of ended.
    assert log[-1].ended is None and q.holder().name == "s28"


def test_lease_manager_view(clock: Clock) -> None:
    """The operator lease as server.deps and the lease routes see it (moved here from
    test_units.py): TTL expiry, 401/403, the lecturer's revoke."""
    leases = LeaseManager(10.0, lecturer_token="lecturer-token", clock=clock)
    token, lease = leases.acquire("alice")
    assert lease.holder == "alice" and leases.require(token) == "alice"
    assert lease.expires_in_s == 10.0
    with pytest.raises(LeaseError) as err:
        leases.acquire("bob")
    assert err.value.code == "conflict" and err.value.holder == "alice"
    with pytest.raises(LeaseError) as err:
        leases.require(None)
    assert err.value.code == "unauthorized" and err.value.holder == "alice"
    with pytest.raises(LeaseError) as err:
        leases.require("guess")
    assert err.value.code == "forbidden"
    clock.t += 9.0
    assert leases.heartbeat(token).expires_in_s == 10.0  # renewed: 10 s from now
    clock.t += 9.0
    assert leases.require(token) == "alice"
    clock.t += 1.0  # 10 s since the heartbeat: expired
    assert leases.current() is None
    with pytest.raises(LeaseError):
        leases.require(token)
    token_b, _ = leases.acquire("bob")  # nobody waits: no handover gap holds bob up
    assert leases.require("lecturer-token") == "lecturer"  # the lecturer operates any time
    assert leases.release("lecturer-token") == "bob"
    with pytest.raises(LeaseError):
        leases.require(token_b)
    with pytest.raises(QueueError) as blocked:
        leases.acquire("Bob")  # revoked: not straight back
    assert blocked.value.code == "blocked"


def test_class_code(clock: Clock) -> None:
    q = ClassQueue(QueueConfig(class_code="flex-3B"), lecturer_token=LECTURER, clock=clock)
    for code in (None, "flex-3b", "flex-3B\u00e9"):
        with pytest.raises(QueueError) as refused:
            q.join("Ann", code=code)
        assert refused.value.status == 403 and refused.value.field == "code"
        with pytest.raises(QueueError):
            q.acquire("Ann", code=code)  # the old lease call needs it too
    assert q.join("Ann", code="flex-3B")["position"] == 0
    assert q.snapshot()["class_code_required"] is True


def test_migrations_render_for_postgresql() -> None:
    """The same migration as PostgreSQL DDL (Alembic's offline mode; no server needed): the
    SQL stays within types both databases have."""
    import io

    from alembic import command
    from alembic.config import Config

    from server.db import MIGRATIONS_DIR

    out = io.StringIO()
    cfg = Config(output_buffer=out)
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    cfg.set_main_option("sqlalchemy.url", "postgresql://lab@localhost/flexlab")
    command.upgrade(cfg, "head", sql=True)
    ddl = out.getvalue()
    for table in ("queue_entries", "queue_flags", "rejoin_blocks", "sessions", "session_runs"):
        assert f"CREATE TABLE {table}" in ddl
    assert "SERIAL" in ddl and "FLOAT" in ddl and "BOOLEAN" in ddl
    assert "REFERENCES sessions (id)" in ddl


def test_the_gap_starts_once_the_rig_is_safe(q: ClassQueue, clock: Clock) -> None:
    """With a slot timer (wait_for_safe), nobody is offered the rig while it is being stopped
    and homed, however long that takes; the full gap follows."""
    q.wait_for_safe = True
    a = q.join("Alice")
    q.confirm(a["token"])
    q.join("Bob")
    q.leave(a["token"])
    assert [x.home for x in q.take_actions()] == [True]
    clock.t += 100  # homing a slow rig
    snap = q.snapshot()
    assert snap["holder"] is None and snap["handover"]["making_safe"] is True
    assert snap["waiting"][0]["eta_s"] == CFG.handover_s
    assert q.next_deadline() is None
    q.rig_safe()
    assert q.next_deadline() == clock.t + CFG.handover_s
    clock.t += CFG.handover_s
    assert q.snapshot()["holder"]["name"] == "Bob"


def test_preempt_and_a_direct_take_wait_for_the_stop(q: ClassQueue, clock: Clock) -> None:
    """With a slot timer, preempt answers only once the student's run is stopped, and a
    direct POST /api/lease after a slot end waits for that slot's stop: a new holder's first
    run is never cut by the previous slot's end. A thread plays the timer."""
    q.wait_for_safe = True
    kicked = threading.Event()
    q.listeners.append(kicked.set)
    done: list[str] = []

    def timer() -> None:
        while len(done) < 2:
            kicked.wait()
            kicked.clear()
            acts = q.take_actions()
            done.extend(a.reason for a in acts)
            if acts:
                q.rig_safe()

    t = threading.Thread(target=timer, daemon=True)
    t.start()
    a = q.join("Alice")
    q.confirm(a["token"])
    assert q.preempt(LECTURER) == "Alice"
    assert done == ["preempted"]  # stopped before preempt answered
    q.lecturer_release(LECTURER)
    q.leave(a["token"])  # Alice was offered again; she leaves: nobody waits now
    token, _ = q.acquire("Bea")
    assert done == ["preempted", "released"]  # the lecturer's slot end was carried out first
    assert q.operator(token) == "Bea"
    t.join(5)


def test_a_failing_database_never_fails_the_queue(tmp_path: Path, clock: Clock) -> None:
    """The lab database loses its tables under the server (a real SQLite error, not a stand-in):
    joins, offers and slot ends go on in memory, the snapshot says so; once the tables are
    back, everything done meanwhile is written, in order."""
    from sqlalchemy import text

    from server.classroom.persist import BackgroundStore

    store = BackgroundStore(default_url(tmp_path), clock=clock)
    engine = store.engine
    assert engine is not None and not store.degraded
    q = ClassQueue(CFG, lecturer_token=LECTURER, clock=clock, store=store)
    a = q.join("Alice")
    assert store.flush(5.0)
    with engine.begin() as db:
        db.execute(text("ALTER TABLE queue_entries RENAME TO gone"))
        db.execute(text("ALTER TABLE session_runs RENAME TO gone_runs"))
    b = q.join("Bob")  # saving the queue fails (in the writer thread)
    assert b["position"] == 1
    assert not store.flush(0.5)  # nothing goes through: the writer retries
    assert "saving the queue" in q.snapshot()["store_error"]
    q.confirm(a["token"])
    q.note_run(3, "Alice")  # filing the run waits too
    q.leave(a["token"])
    clock.t += CFG.handover_s
    assert q.snapshot()["holder"]["name"] == "Bob"
    with engine.begin() as db:
        db.execute(text("ALTER TABLE gone RENAME TO queue_entries"))
        db.execute(text("ALTER TABLE gone_runs RENAME TO session_runs"))
    q.join("Cy")
    assert store.flush(10.0)
    assert q.snapshot()["store_error"] is None
    recs = store.sessions()
    assert [(r.name, r.ended) for r in recs] == [("Alice", "left"), ("Bob", None)]
    assert recs[0].runs[0]["id"] == 3  # filed once the table was back
    store.close()

