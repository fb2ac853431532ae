"""The class queue: who operates the rig, for how long, and who is next.

A state machine with an injected wall clock and no threads of its own. Every public method
first *advances* it to ``clock()`` (ending slots whose time is up, skipping offers nobody
confirmed, closing a handover, offering the rig to the head of the queue), so the rules hold
whoever calls; ``next_deadline()`` tells the slot timer when to call ``advance()`` if nobody
does. What the rig must do (stop the run, home) is left in ``take_actions()`` for the caller.

States of the rig's one slot::

    free --offer--> offered --confirm--> active --time up / no heartbeat / left / skipped
                       |                   |        / revoked--> handover --handover_s--> free
                       +-- not confirmed within confirm_s (skipped) --------------------> free

With a slot timer attached (``wait_for_safe``) the handover gap starts when the timer reports
the rig safe (``rig_safe()``, after the stop and the homing), so the next student never gets a
rig that is still moving; without one it starts at the slot's end.

The lecturer may ``preempt`` at any time (the student goes back to the head of the queue) and
``lecturer_release`` hands the rig back through a handover. ``pause`` freezes every slot,
confirm and handover deadline; ``maintenance`` closes the queue to joins and offers. A slot that
runs out while nobody waits is renewed: the holder keeps the rig until someone is waiting.

Tokens are stored and compared only as SHA-256 digests of their UTF-8 bytes
(``hmac.compare_digest`` on bytes: any header text compares, never raises).
"""

from __future__ import annotations

import hashlib
import hmac
import math
import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

from ..errors import LabError, LeaseError
from .names import NameError_, clean_name, is_reserved, name_key
from .store import (
    BlockRecord,
    MemoryStore,
    QueueSnapshot,
    QueueStore,
    SessionRecord,
    WaitingRecord,
)

__all__ = [
    "ClassQueue",
    "QueueConfig",
    "QueueError",
    "Slot",
    "Waiting",
    "Action",
    "token_digest",
    "name_key",
    "END_REASONS",
]

END_REASONS = ("expired", "left", "skipped", "preempted", "revoked", "released", "interrupted")
EndReason = Literal["expired", "left", "skipped", "preempted", "revoked", "released", "interrupted"]
LECTURER = "lecturer"


class QueueError(LabError):
    """A queue rule was broken (carries its HTTP status, like every ``LabError``)."""


def token_digest(token: str) -> str:
    """SHA-256 hex digest of a token's UTF-8 bytes (any text, surrogates included)."""
    return hashlib.sha256(token.encode("utf-8", "surrogatepass")).hexdigest()


def same_digest(a: str | None, b: str | None) -> bool:
    """Constant-time equality of two digests (False when either is missing)."""
    return bool(a and b) and hmac.compare_digest(a.encode("ascii"), b.encode("ascii"))


def normal_name(name: str) -> str:
    """A display name: NFKC, whitespace collapsed; 422 naming ``name`` when it may not be one
    (controls, bidi overrides, invisible characters, blank: ``server.classroom.names``)."""
    try:
        return clean_name(name)
    except NameError_ as exc:
        raise QueueError(422, "invalid", str(exc), "name") from None


@dataclass(frozen=True)
class QueueConfig:
    """The class rules, all times in seconds."""

    slot_s: float = 600.0
    confirm_s: float = 60.0
    handover_s: float = 10.0
    lease_ttl_s: float = 10.0
    rejoin_block_s: float = 120.0
    class_code: str | None = None
    queue_max: int = 200  # people waiting at most (FLEXLAB_QUEUE_MAX); beyond: 429

    def __post_init__(self) -> None:
        for name in ("slot_s", "confirm_s", "lease_ttl_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("handover_s", "rejoin_block_s"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.queue_max < 1:
            raise ValueError(f"queue_max must be >= 1, got {self.queue_max}")


@dataclass
class Waiting:
    """Someone in the waiting list."""

    name: str
    digest: str
    joined_at: float  # [s] wall clock
    tab: str | None = None  # digest of the browser tab that joined (X-Flexlab-Tab), if sent


@dataclass
class Slot:
    """The rig's slot: offered to, or held by, one person (or the lecturer)."""

    session_id: int
    name: str
    digest: str | None  # None: the lecturer (any lecturer-token call)
    phase: Literal["offered", "active"]
    offered_at: float  # [s] wall clock
    started_at: float | None = None  # [s] when confirmed
    deadline: float = math.inf  # [s] confirm-by (offered) or slot end (active)
    last_seen: float = 0.0  # [s] last heartbeat
    frozen_left_s: float | None = None  # [s] deadline - now while paused
    joined_at: float = 0.0  # kept so a preempted student goes back with their place
    tab: str | None = None  # the tab's digest (a revoke's block follows it)

    @property
    def lecturer(self) -> bool:
        return self.digest is None


@dataclass(frozen=True)
class Action:
    """Something the rig must do now: ``stop`` the run, then ``home`` it if asked."""

    kind: Literal["stop"]
    home: bool
    reason: str


@dataclass
class _State:
    waiting: list[Waiting] = field(default_factory=list)
    slot: Slot | None = None
    handover_until: float | None = None
    handover_frozen_s: float | None = None
    handover_pending: bool = False  # the rig is being made safe; the gap starts after
    paused: bool = False
    maintenance: bool = False
    message: str = ""
    blocks: dict[str, float] = field(default_factory=dict)  # "name:<key>"/"token:<dg>" -> until
    blocks_expire_at: float = math.inf  # [s] the earliest ``until`` in ``blocks``


class ClassQueue:
    """Thread-safe queue of one rig. See the module docstring for the rules."""

    def __init__(
        self,
        config: QueueConfig | None = None,
        *,
        lecturer_token: str | None = None,
        clock: Callable[[], float] = time.time,
        store: QueueStore | None = None,
    ) -> None:
        self.config = config or QueueConfig()
        self._lecturer = token_digest(lecturer_token) if lecturer_token else None
        self.clock = clock
        self._lock = threading.RLock()
        self._acted = threading.Condition(self._lock)  # rig actions done (``rig_safe``)
        self._in_flight = 0  # actions handed to the timer and not yet reported done
        self._s = _State()
        self._actions: list[Action] = []
        self.version = 0
        self.listeners: list[Callable[[], None]] = []
        # True once a slot timer executes the actions and reports ``rig_safe()``: then the
        # handover gap starts when the rig is safe, not when the slot ends.
        self.wait_for_safe = False
        #: How the last slot's end left the rig (``Classroom.act``): homed, or why not.
        self.rig_after_slot: dict[str, Any] | None = None
        self.store: QueueStore = MemoryStore()
        self._blocks_cache: list[BlockRecord] | None = None
        self.attach_store(store or self.store)

    # --- persistence ---------------------------------------------------------------------
    def attach_store(self, store: QueueStore) -> None:
        """Use ``store`` from now on: load its queue; a slot it left open ends ``interrupted``."""
        with self._lock:
            now = self.clock()
            snap = store.load(now)
            self.store = store
            s = _State(
                waiting=[Waiting(w.name, w.digest, w.joined_at) for w in snap.waiting],
                paused=snap.paused,
                maintenance=snap.maintenance,
                message=snap.message,
                blocks={b.key: b.until for b in snap.blocks if b.until > now},
            )
            self._s = s
            self._blocks_changed()
            self._actions.clear()
            self._advance(now)
            self._changed()
        self._notify()

    def _save_queue(self) -> None:
        s = self._s
        self.store.save_queue(
            QueueSnapshot(
                waiting=[WaitingRecord(w.name, w.digest, w.joined_at) for w in s.waiting],
                paused=s.paused,
                maintenance=s.maintenance,
                message=s.message,
                blocks=self._block_records(),
            )
        )

    def _block_records(self) -> list[BlockRecord]:
        """The blocks as records, rebuilt only after they changed (``_blocks_changed``): a
        queue change costs nothing per block, whatever their number."""
        if self._blocks_cache is None:
            self._blocks_cache = [BlockRecord(k, u) for k, u in self._s.blocks.items()]
        return self._blocks_cache

    def _blocks_changed(self) -> None:
        s = self._s
        s.blocks_expire_at = min(s.blocks.values(), default=math.inf)
        self._blocks_cache = None

    # --- identity ------------------------------------------------------------------------
    def is_lecturer(self, token: str | None) -> bool:
        """True when ``token`` is the configured lecturer token."""
        return bool(token) and same_digest(token_digest(token), self._lecturer)

    def require_lecturer(self, token: str | None) -> None:
        if self._lecturer is None:
            why = "this call needs the lecturer token, and none is set (FLEXLAB_LECTURER_TOKEN)"
        else:
            why = "this call needs the lecturer token"
        if not token:
            raise LeaseError("unauthorized", why)
        if not self.is_lecturer(token):
            raise LeaseError("forbidden", why)

    def _find(self, token: str | None) -> tuple[Slot | None, int | None]:
        """(the slot if ``token`` holds it, the 0-based waiting index if it waits)."""
        if not token:
            return None, None
        dg = token_digest(token)
        slot = self._s.slot
        if slot is not None and same_digest(dg, slot.digest):
            return slot, None
        for i, w in enumerate(self._s.waiting):
            if same_digest(dg, w.digest):
                return None, i
        return None, None

    # --- queries -------------------------------------------------------------------------
    def snapshot(self, token: str | None = None) -> dict[str, Any]:
        """The whole queue as ``GET /api/queue`` shows it (never a token)."""
        with self._lock:
            now = self._tick()
            s, c = self._s, self.config
            slot = s.slot
            holder = None
            if slot is not None:
                left = self._left(slot, now)
                holder = {
                    "name": slot.name,
                    "role": LECTURER if slot.lecturer else "student",
                    "phase": slot.phase,
                    "since": slot.started_at or slot.offered_at,
                    "slot_ends_at": None
                    if slot.lecturer or slot.phase != "active" or s.paused
                    else slot.deadline,
                    "time_left_s": None if slot.lecturer or slot.phase != "active" else left,
                    "confirm_by": slot.deadline
                    if slot.phase == "offered" and not s.paused
                    else None,
                    "confirm_left_s": left if slot.phase == "offered" else None,
                }
            handover = None
            left_h = self._handover_left(now)
            if left_h is not None:
                handover = {
                    "until": s.handover_until,
                    "left_s": left_h,
                    "making_safe": s.handover_pending,
                }
            etas = self._etas(now)
            out: dict[str, Any] = {
                "holder": holder,
                "handover": handover,
                "waiting": [
                    {"name": w.name, "position": i + 1, "eta_s": etas[i]}
                    for i, w in enumerate(s.waiting)
                ],
                "queue_size": len(s.waiting),
                "paused": s.paused,
                "maintenance": s.maintenance,
                "message": s.message or None,
                "slot_s": c.slot_s,
                "confirm_s": c.confirm_s,
                "handover_s": c.handover_s,
                "lease_ttl_s": c.lease_ttl_s,
                "rejoin_block_s": c.rejoin_block_s,
                "class_code_required": bool(c.class_code),
                "store_error": getattr(self.store, "error", None),
                "rig_after_slot": self.rig_after_slot,
                "now": now,
                "version": self.version,
                "you": self._you(token, now, etas),
            }
            return out

    def _you(self, token: str | None, now: float, etas: list[float]) -> dict[str, Any] | None:
        if not token:
            return None
        if self.is_lecturer(token):
            return {"role": LECTURER, "position": None, "eta_s": None}
        slot, idx = self._find(token)
        if slot is not None:
            return {
                "role": "operator",
                "name": slot.name,
                "phase": slot.phase,
                "position": 0,
                "eta_s": 0.0,
            }
        if idx is not None:
            w = self._s.waiting[idx]
            return {"role": "waiting", "name": w.name, "position": idx + 1, "eta_s": etas[idx]}
        return {"role": "observer", "position": None, "eta_s": None}

    def _left(self, slot: Slot, now: float) -> float:
        if slot.frozen_left_s is not None:
            return slot.frozen_left_s
        return max(0.0, slot.deadline - now) if math.isfinite(slot.deadline) else math.inf

    def _etas(self, now: float) -> list[float]:
        """[s] the estimated wait of each waiting place, assuming full slots, prompt confirms.

        Until the rig is free for the head: the holder's time left plus the handover gap (a
        holder still to confirm counts a full slot; the lecturer counts nothing: unknown);
        each place before yours adds one slot and one handover.
        """
        s, c = self._s, self.config
        base = 0.0
        slot = s.slot
        if slot is not None and not slot.lecturer:
            base = (self._left(slot, now) if slot.phase == "active" else c.slot_s) + c.handover_s
        elif slot is None:
            base = self._handover_left(now) or 0.0
        return [base + i * (c.slot_s + c.handover_s) for i in range(len(s.waiting))]

    def _handover_left(self, now: float) -> float | None:
        """[s] left of the handover gap (a full gap while the rig is made safe), or None."""
        s = self._s
        if s.handover_pending:
            return self.config.handover_s
        if s.handover_frozen_s is not None:
            return s.handover_frozen_s
        if s.handover_until is not None:
            return max(0.0, s.handover_until - now)
        return None

    def rig_safe(self) -> None:
        """The slot timer made the rig safe (run stopped, rig homed): the gap starts now."""
        with self._lock:
            s = self._s
            self._in_flight = 0
            self._acted.notify_all()
            if s.handover_pending:
                s.handover_pending = False
                if s.paused:
                    s.handover_frozen_s = self.config.handover_s
                else:
                    s.handover_until = self.clock() + self.config.handover_s
                self._changed()
        self._notify()

    def next_deadline(self) -> float | None:
        """[s] wall-clock time of the next transition due with no call, or None."""
        with self._lock:
            s = self._s
            times: list[float] = []
            slot = s.slot
            if slot is not None and not slot.lecturer:
                if slot.frozen_left_s is None:
                    times.append(slot.deadline)
                if slot.phase == "active":
                    times.append(slot.last_seen + self.config.lease_ttl_s)
            if s.handover_until is not None:
                times.append(s.handover_until)
            finite = [t for t in times if math.isfinite(t)]
            return min(finite) if finite else None

    # --- the lease view (server.lease.LeaseManager delegates here) ----------------------
    def holder(self) -> Slot | None:
        with self._lock:
            self._tick()
            return self._s.slot

    def operator(self, token: str | None) -> str:
        """The name allowed to change the rig with ``token``: the lecturer, or the confirmed
        holder. Raises LeaseError 401 (no token) or 403 otherwise."""
        with self._lock:
            self._tick()
            slot = self._s.slot
            who = slot.name if slot is not None else None
            if not token:
                held = f" (held by {who!r})" if who else ""
                raise LeaseError(
                    "unauthorized",
                    f"this call needs the operator lease{held}: POST /api/lease (or join the "
                    "queue, POST /api/queue), then send 'Authorization: Bearer <token>'",
                    holder=who,
                )
            if self.is_lecturer(token):
                return LECTURER
            mine, idx = self._find(token)
            if mine is not None:
                if mine.phase == "offered":
                    raise LeaseError(
                        "forbidden",
                        "it is your turn: confirm it first with POST /api/queue/confirm",
                        holder=who,
                    )
                return mine.name
            if idx is not None:
                raise LeaseError(
                    "forbidden",
                    f"not your turn yet: you are number {idx + 1} in the queue",
                    holder=who,
                )
            if slot is None:
                raise LeaseError("forbidden", "no lease is held (it expired or was revoked)")
            raise LeaseError("forbidden", f"the lease is held by {who!r}", holder=who)

    def acquire(
        self, name: str, token: str | None = None, code: str | None = None, tab: str | None = None
    ) -> tuple[str, Slot]:
        """``POST /api/lease``: take the free rig at once (no queue, no confirm), renew your
        own slot, or confirm an offer. Refused with 409 naming the holder (and the queue)
        when the rig is held or people wait."""
        with self._lock:
            now = self._tick()
            s = self._s
            mine, idx = self._find(token)
            if mine is not None:
                if mine.phase == "offered":
                    self._confirm(mine, now)
                mine.last_seen = now
                self._changed()
                return token or "", mine
            self._check_open(code)
            self._await_actions()
            now = self._tick()
            if s.slot is not None or s.waiting:
                who = s.slot.name if s.slot is not None else None
                held = f"the rig is held by {who!r}" if who else "people are waiting for the rig"
                raise LeaseError(
                    "conflict",
                    f'{held}: join the queue at /api/queue (POST {{"name": ...}}; '
                    "GET /api/queue shows your place)",
                    holder=who,
                )
            tab_dg = token_digest(tab) if tab else None
            name = self._check_name(name, None, now, tab_dg)
            # Nobody waits: a handover gap in progress (its stop and home are already under
            # way) does not hold up a direct taker, as before the queue existed.
            s.handover_until = s.handover_frozen_s = None
            s.handover_pending = False
            new_token = secrets.token_urlsafe(24)
            slot = self._offer(Waiting(name, token_digest(new_token), now, tab_dg), now)
            self._confirm(slot, now)
            self._changed()
        self._notify()
        return new_token, slot

    def heartbeat(self, token: str | None) -> Slot:
        """Keep your slot (the holder's token): within ``lease_ttl_s`` [s] or it ends."""
        with self._lock:
            now = self._tick()
            mine, _ = self._find(token)
            slot = self._s.slot
            if mine is None and slot is not None and slot.lecturer and self.is_lecturer(token):
                return slot  # the lecturer's own hold has no clock: nothing to renew
            if mine is None:
                if self.is_lecturer(token):
                    raise LeaseError(
                        "forbidden",
                        "the lecturer operates without a lease; POST /api/lease/preempt takes "
                        "the rig",
                    )
                self.operator(token)  # raises the right 401/403
                raise LeaseError("forbidden", "only the holder of the slot sends heartbeats")
            mine.last_seen = now
            return mine

    def release(self, token: str | None) -> str:
        """``DELETE /api/lease``: the holder leaves; the lecturer revokes the holder (blocked
        from rejoining) or ends their own hold. Returns who lost it ("" if nobody)."""
        with self._lock:
            now = self._tick()
            slot = self._s.slot
            if self.is_lecturer(token):
                if slot is None:
                    return ""
                if slot.lecturer:
                    self._end(slot, now, "released", "the lecturer released the rig")
                else:
                    self._block(slot.name, slot.digest, now, slot.tab)
                    self._end(slot, now, "revoked", "revoked by the lecturer")
                name = slot.name
            else:
                mine, _ = self._find(token)
                if mine is None:
                    self.operator(token)  # raises the right 401/403
                    raise LeaseError("forbidden", "you do not hold the lease")
                self._end(mine, now, "left", "gave the rig back")
                name = mine.name
            self._advance(now)
            self._changed()
        self._notify()
        return name

    # --- students ------------------------------------------------------------------------
    def join(
        self, name: str, token: str | None = None, code: str | None = None, tab: str | None = None
    ) -> dict[str, Any]:
        """``POST /api/queue``: join at the back. The same person (by token, by name) gets
        their existing place back, never a second one."""
        with self._lock:
            now = self._tick()
            mine, idx = self._find(token)
            if mine is not None or idx is not None:
                held = mine.name if mine is not None else self._s.waiting[idx or 0].name
                if name_key(held) != name_key(name):
                    raise QueueError(
                        409, "conflict", f"you are already in the queue as {held!r}", "name"
                    )
                return self._join_answer(token or "", now)
            self._check_open(code)
            tab_dg = token_digest(tab) if tab else None
            name = self._check_name(name, token_digest(token) if token else None, now, tab_dg)
            c = self.config
            if len(self._s.waiting) >= c.queue_max:
                wait = min(c.slot_s + c.handover_s, 60.0)
                raise QueueError(
                    429,
                    "queue_full",
                    f"the queue is full ({c.queue_max} waiting, FLEXLAB_QUEUE_MAX): "
                    f"try again in {math.ceil(wait)} s",
                    None,
                    retry_after_s=wait,
                )
            new_token = secrets.token_urlsafe(24)
            self._s.waiting.append(Waiting(name, token_digest(new_token), now, tab_dg))
            self._save_queue()
            self._advance(now)
            self._changed()
            answer = self._join_answer(new_token, now)
        self._notify()
        return answer

    def place(self, token: str | None) -> dict[str, Any]:
        """Your place, as ``join`` answers it (your token must be in the queue)."""
        with self._lock:
            now = self._tick()
            mine, idx = self._find(token)
            if mine is None and idx is None:
                if not token:
                    raise LeaseError("unauthorized", "send your queue token as a bearer token")
                raise LeaseError("forbidden", "this token is not in the queue")
            return self._join_answer(token or "", now)

    def _join_answer(self, token: str, now: float) -> dict[str, Any]:
        mine, idx = self._find(token)
        etas = self._etas(now)
        return {
            "token": token,
            "name": mine.name if mine else self._s.waiting[idx or 0].name,
            "position": 0 if mine is not None else (idx or 0) + 1,
            "queue_size": len(self._s.waiting),
            "eta_s": 0.0 if mine is not None else etas[idx or 0],
            "phase": mine.phase if mine is not None else "waiting",
            "confirm_s": self.config.confirm_s,
        }

    def leave(self, token: str | None) -> str:
        """``DELETE /api/queue``: leave the queue, or give up your slot. Returns your name."""
        with self._lock:
            now = self._tick()
            mine, idx = self._find(token)
            if mine is not None:
                self._end(mine, now, "left", "left the queue")
                name = mine.name
            elif idx is not None:
                name = self._leave_waiting(idx)
            elif not token:
                raise LeaseError("unauthorized", "send your queue token as a bearer token")
            else:
                raise LeaseError("forbidden", "this token is not in the queue")
            self._advance(now)
            self._changed()
        self._notify()
        return name

    def _leave_waiting(self, idx: int) -> str:
        w = self._s.waiting.pop(idx)
        self._save_queue()
        self._changed()
        return w.name

    def confirm(self, token: str | None) -> Slot:
        """``POST /api/queue/confirm``: take the slot you were offered; the slot starts now."""
        with self._lock:
            now = self._tick()
            mine, idx = self._find(token)
            if mine is None:
                if idx is not None:
                    raise QueueError(
                        409, "conflict", f"not your turn yet: you are number {idx + 1}"
                    )
                if not token:
                    raise LeaseError("unauthorized", "send your queue token as a bearer token")
                raise LeaseError("forbidden", "this token is not in the queue (skipped?)")
            if mine.phase == "offered":
                self._confirm(mine, now)
                self._changed()
            else:
                mine.last_seen = now
        self._notify()
        return mine

    # --- the lecturer --------------------------------------------------------------------
    def skip(self, token: str | None) -> str:
        """Skip whoever holds or is offered the slot (they may rejoin at the back)."""
        with self._lock:
            self.require_lecturer(token)
            now = self._tick()
            slot = self._s.slot
            if slot is None or slot.lecturer:
                raise QueueError(409, "conflict", "no student holds the slot")
            self._end(slot, now, "skipped", "skipped by the lecturer")
            self._advance(now)
            self._changed()
        self._notify()
        return slot.name

    def remove(self, token: str | None, name: str) -> str:
        """Take ``name`` out of the queue (or off the rig: ``revoked``); blocked from
        rejoining for ``rejoin_block_s``."""
        with self._lock:
            self.require_lecturer(token)
            now = self._tick()
            key = name_key(name)
            slot = self._s.slot
            if slot is not None and not slot.lecturer and name_key(slot.name) == key:
                self._block(slot.name, slot.digest, now, slot.tab)
                self._end(slot, now, "revoked", "removed by the lecturer")
                self._advance(now)
                self._changed()
                removed = slot.name
            else:
                idx = self._index_of(key)
                w = self._s.waiting[idx]
                self._block(w.name, w.digest, now, w.tab)
                self._s.waiting.pop(idx)
                self._save_queue()
                self._advance(now)
                self._changed()
                removed = w.name
        self._notify()
        return removed

    def move(self, token: str | None, name: str, position: int) -> int:
        """Move a waiting ``name`` to ``position`` (1 = next; beyond the end = last)."""
        with self._lock:
            self.require_lecturer(token)
            now = self._tick()
            idx = self._index_of(name_key(name))
            w = self._s.waiting.pop(idx)
            new = min(max(int(position), 1), len(self._s.waiting) + 1) - 1
            self._s.waiting.insert(new, w)
            self._save_queue()
            self._advance(now)
            self._changed()
        self._notify()
        return new + 1

    def _index_of(self, key: str) -> int:
        for i, w in enumerate(self._s.waiting):
            if name_key(w.name) == key:
                return i
        raise QueueError(404, "not_found", "nobody of that name is in the queue", "name")

    def extend(self, token: str | None, seconds: float) -> Slot:
        """Give the running slot ``seconds`` [s] more."""
        with self._lock:
            self.require_lecturer(token)
            self._tick()
            slot = self._s.slot
            if slot is None or slot.lecturer or slot.phase != "active":
                raise QueueError(409, "conflict", "no slot is in progress")
            if slot.frozen_left_s is not None:
                slot.frozen_left_s += seconds
            else:
                slot.deadline += seconds
            self._changed()
        self._notify()
        return slot

    def pause(self, token: str | None) -> None:
        """Freeze the slot, confirm and handover clocks; no offers until ``resume``."""
        with self._lock:
            self.require_lecturer(token)
            now = self._tick()
            s = self._s
            if not s.paused:
                s.paused = True
                if s.slot is not None and not s.slot.lecturer:
                    s.slot.frozen_left_s = self._left(s.slot, now)
                if s.handover_until is not None:
                    s.handover_frozen_s = max(0.0, s.handover_until - now)
                    s.handover_until = None
                self._save_queue()
                self._changed()
        self._notify()

    def resume(self, token: str | None) -> None:
        with self._lock:
            self.require_lecturer(token)
            now = self._tick()
            s = self._s
            if s.paused:
                s.paused = False
                self._unfreeze(now)
                self._save_queue()
                self._advance(now)
                self._changed()
        self._notify()

    def _unfreeze(self, now: float) -> None:
        s = self._s
        if s.slot is not None and s.slot.frozen_left_s is not None:
            s.slot.deadline = now + s.slot.frozen_left_s
            s.slot.frozen_left_s = None
        if s.handover_frozen_s is not None:
            s.handover_until = now + s.handover_frozen_s
            s.handover_frozen_s = None

    def set_maintenance(self, token: str | None, on: bool, message: str = "") -> None:
        """Close (``on``) or reopen the queue to students; the message is shown to all.

        A student holding (or offered) the rig loses it at once, as in a preempt: their run
        is stopped and they go back to the head of the queue, first offered when maintenance
        ends. The lecturer's own hold is left alone (they may be the one fixing the rig)."""
        with self._lock:
            self.require_lecturer(token)
            now = self._tick()
            s = self._s
            slot = s.slot
            if on and slot is not None and not slot.lecturer:
                detail = f"maintenance: {message}" if message else "the rig went into maintenance"
                self._end(slot, now, "preempted", detail[:200], handover=False)
                if slot.phase == "active":
                    self._actions.append(Action("stop", home=False, reason="maintenance"))
                s.waiting.insert(
                    0, Waiting(slot.name, slot.digest or "", slot.joined_at, slot.tab)
                )
            self._s.maintenance = bool(on)
            self._s.message = message if on else ""
            self._save_queue()
            self._advance(now)
            self._changed()
        self._notify()

    def preempt(self, token: str | None) -> str | None:
        """The lecturer takes the rig now: a student's run is stopped and they go back to the
        head of the queue. Returns the student's name (None if nobody held it)."""
        with self._lock:
            self.require_lecturer(token)
            now = self._tick()
            s = self._s
            slot = s.slot
            if slot is not None and slot.lecturer:
                return None
            student = None
            if slot is not None:
                self._end(slot, now, "preempted", "the lecturer took the rig", handover=False)
                self._actions.append(Action("stop", home=False, reason="preempted"))
                s.waiting.insert(
                    0, Waiting(slot.name, slot.digest or "", slot.joined_at, slot.tab)
                )
                self._save_queue()
                student = slot.name
            s.handover_until = s.handover_frozen_s = None
            s.handover_pending = False
            sid = self.store.open_session(LECTURER, True, now)
            s.slot = Slot(sid, LECTURER, None, "active", now, started_at=now, last_seen=now)
            self.store.start_session(sid, now)
            self._changed()
            self._notify()
            self._await_actions()  # answer once the student's run is stopped
        return student

    def lecturer_release(self, token: str | None) -> None:
        """The lecturer hands the rig back: stop, home, handover, then the head's offer."""
        with self._lock:
            self.require_lecturer(token)
            now = self._tick()
            slot = self._s.slot
            if slot is None or not slot.lecturer:
                raise QueueError(409, "conflict", "the lecturer does not hold the rig")
            self._end(slot, now, "released", "the lecturer handed the rig back")
            self._advance(now)
            self._changed()
        self._notify()

    def sessions(
        self, token: str | None, since: float | None = None, until: float | None = None
    ) -> list[SessionRecord]:
        """The lecturer's sessions log: slots offered in [since, until), oldest first."""
        self.require_lecturer(token)
        # Not under the queue's lock: the store reads its database (bounded) on this thread.
        return self.store.sessions(since, until)

    def restore(self, snap: QueueSnapshot) -> None:
        """The database answers again after a start without it: merge in the queue it had
        saved. Those who waited before the restart go first, in their order; nobody twice
        (by token or name); blocks keep the later end; pause and maintenance stay on if
        either side had them on."""
        with self._lock:
            now = self.clock()
            s = self._s
            seen = {w.digest for w in s.waiting} | {name_key(w.name) for w in s.waiting}
            if s.slot is not None:
                seen |= {s.slot.digest or "", name_key(s.slot.name)}
            earlier = [
                Waiting(w.name, w.digest, w.joined_at)
                for w in snap.waiting
                if w.digest not in seen and name_key(w.name) not in seen
            ]
            s.waiting[:0] = earlier
            for b in snap.blocks:
                if b.until > now:
                    s.blocks[b.key] = max(b.until, s.blocks.get(b.key, 0.0))
            self._blocks_changed()
            if snap.maintenance and not s.maintenance:
                s.maintenance, s.message = True, snap.message
            if snap.paused and not s.paused:
                s.paused = True
                if s.slot is not None and not s.slot.lecturer:
                    s.slot.frozen_left_s = self._left(s.slot, now)
            self._save_queue()
            self._advance(now)
            self._changed()
        self._notify()

    # --- runs ----------------------------------------------------------------------------
    def note_run(self, run_id: int, operator: str | None) -> None:
        """A run started: file it under the slot in progress (if any)."""
        with self._lock:
            slot = self._s.slot
            if slot is not None:
                self.store.add_run(slot.session_id, int(run_id), operator, self.clock())

    # --- the timer's side ----------------------------------------------------------------
    def advance(self) -> list[Action]:
        """Apply every transition due by now; returns (and clears) the rig actions due."""
        with self._lock:
            self._tick()
            return self.take_actions()

    def take_actions(self) -> list[Action]:
        with self._lock:
            out, self._actions = self._actions, []
            self._in_flight += len(out)
            return out

    def _await_actions(self, timeout_s: float = 10.0) -> None:
        """(Lock held.) With a slot timer, wait until it has carried out every rig action
        due (a run stopped) — so a new holder's first run is never stopped by the previous
        slot's end. Bounded: a rig that cannot stop in time is not waited for longer."""
        if not self.wait_for_safe:
            return
        deadline = time.monotonic() + timeout_s
        while self._actions or self._in_flight:
            if self._actions:
                self._notify()  # kick the timer
            left = deadline - time.monotonic()
            if left <= 0:
                return
            self._acted.wait(left)

    # --- internals (lock held) -----------------------------------------------------------
    def _tick(self) -> float:
        now = self.clock()
        before = self.version
        self._advance(now)
        if self.version != before:
            # Listeners run outside the lock where possible; a tick inside a query still
            # notifies (RLock: re-entrant, listeners must not block).
            self._notify()
        return now

    def _changed(self) -> None:
        self.version += 1

    def _notify(self) -> None:
        for listener in list(self.listeners):
            try:
                listener()
            except Exception:  # noqa: BLE001 - a listener never breaks the queue
                pass

    def _check_open(self, code: str | None) -> None:
        c, s = self.config, self._s
        if s.maintenance:
            msg = s.message or "the rig is under maintenance"
            raise QueueError(503, "maintenance", f"the queue is closed: {msg}")
        if c.class_code and not (
            code
            and hmac.compare_digest(
                code.encode("utf-8", "surrogatepass"), c.class_code.encode("utf-8")
            )
        ):
            raise QueueError(403, "forbidden", "a valid class code is needed to join", "code")

    def _check_name(
        self, name: str, digest: str | None, now: float, tab: str | None = None
    ) -> str:
        name = normal_name(name)
        key = name_key(name)
        if is_reserved(name):
            raise QueueError(422, "invalid", f"{name!r} reads as 'lecturer': reserved", "name")
        s = self._s
        taken = [w.name for w in s.waiting]
        if s.slot is not None and not s.slot.lecturer:
            taken.append(s.slot.name)
        if any(name_key(t) == key for t in taken):
            raise QueueError(409, "conflict", f"{name!r} is already in the queue", "name")
        until = max(
            s.blocks.get(f"name:{key}", 0.0),
            s.blocks.get(f"token:{digest}", 0.0) if digest else 0.0,
            s.blocks.get(f"tab:{tab}", 0.0) if tab else 0.0,  # another name, the same tab
        )
        if until > now:
            wait = until - now
            raise QueueError(
                403,
                "blocked",
                f"removed by the lecturer: you may rejoin in {math.ceil(wait)} s",
                "name",
                retry_after_s=wait,
            )
        return name

    def _block(self, name: str, digest: str | None, now: float, tab: str | None = None) -> None:
        """Block the person from rejoining: by name (every look-alike), by their token, and
        by their browser tab (so another name typed in the same tab is refused too)."""
        until = now + self.config.rejoin_block_s
        if until <= now:
            return
        self._s.blocks[f"name:{name_key(name)}"] = until
        if digest:
            self._s.blocks[f"token:{digest}"] = until
        if tab:
            self._s.blocks[f"tab:{tab}"] = until
        self._blocks_cache = None
        self._s.blocks_expire_at = min(self._s.blocks_expire_at, until)
        self._save_queue()

    def _offer(self, w: Waiting, now: float) -> Slot:
        sid = self.store.open_session(w.name, False, now)
        slot = Slot(
            sid,
            w.name,
            w.digest,
            "offered",
            now,
            deadline=now + self.config.confirm_s,
            last_seen=now,
            joined_at=w.joined_at,
            tab=w.tab,
        )
        self._s.slot = slot
        self._changed()
        return slot

    def _confirm(self, slot: Slot, now: float) -> None:
        slot.phase = "active"
        slot.started_at = now
        slot.deadline = now + self.config.slot_s
        slot.last_seen = now
        slot.frozen_left_s = None if not self._s.paused else self.config.slot_s
        self.store.start_session(slot.session_id, now)

    def _end(
        self, slot: Slot, at: float, reason: EndReason, detail: str, *, handover: bool = True
    ) -> None:
        """Close the slot; a slot that was operated is followed by stop, home and handover."""
        self.store.end_session(slot.session_id, at, reason, detail)
        self._s.slot = None
        if handover and slot.phase == "active":
            self._actions.append(Action("stop", home=True, reason=reason))
            if self.wait_for_safe:
                self._s.handover_pending = True
            elif self._s.paused:
                self._s.handover_frozen_s = self.config.handover_s
            else:
                self._s.handover_until = at + self.config.handover_s
        self._changed()

    def _advance(self, now: float) -> None:
        s, c = self._s, self.config
        if now >= s.blocks_expire_at:  # one scan when a block is due, not one per call
            for k in [k for k, u in s.blocks.items() if u <= now]:
                del s.blocks[k]
            self._blocks_changed()
            self._save_queue()
        for _ in range(len(s.waiting) + 8):  # each pass makes one transition at most
            slot = s.slot
            if slot is not None and not slot.lecturer:
                if slot.phase == "active" and now >= slot.last_seen + c.lease_ttl_s:
                    at = slot.last_seen + c.lease_ttl_s
                    self._end(slot, at, "expired", f"no heartbeat for {c.lease_ttl_s:g} s")
                    continue
                if slot.frozen_left_s is None and now >= slot.deadline:
                    if slot.phase == "offered":
                        self._end(
                            slot,
                            slot.deadline,
                            "skipped",
                            f"not confirmed within {c.confirm_s:g} s",
                        )
                        continue
                    if not s.waiting:  # nobody waits: the holder keeps the rig
                        periods = math.floor((now - slot.deadline) / c.slot_s) + 1
                        slot.deadline += periods * c.slot_s
                        self._changed()
                        continue
                    self._end(slot, slot.deadline, "expired", "slot time is up")
                    continue
                return
            if slot is not None:  # the lecturer: holds until released
                return
            if s.handover_until is not None:
                if now < s.handover_until:
                    return
                s.handover_until = None
                self._changed()
                continue
            if s.handover_pending or s.handover_frozen_s is not None:
                return
            if s.paused or s.maintenance or not s.waiting:
                return
            w = s.waiting.pop(0)
            self._save_queue()
            self._offer(w, now)
