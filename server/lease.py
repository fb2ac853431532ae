"""The operator lease: at most one caller may change the rig at a time.

Anyone may watch and anyone may hit e-stop. Changing anything needs the lease: ``acquire``
returns a bearer token that stays valid while it is renewed (``heartbeat``) at least every
``ttl_s`` seconds. The lease is the slot of the class queue (``server.classroom.queue``): on a
free rig with nobody waiting ``acquire`` hands it out at once, as it always did; otherwise it
answers 409 pointing at the queue, whose holder's token is the operator token. The lecturer
token may operate at any time and revokes a student's lease (who is then blocked from
rejoining for a while).

Tokens are compared in constant time as bytes (SHA-256 digests of their UTF-8), so any text in
an ``Authorization`` header compares; only their holder ever sees them.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from .errors import LeaseError  # defined there: errors maps it, the queue raises it

if TYPE_CHECKING:
    from .classroom.queue import ClassQueue, QueueConfig, Slot

__all__ = ["Lease", "LeaseManager", "LeaseError"]


@dataclass(frozen=True)
class Lease:
    """A snapshot of the current lease (without its token)."""

    holder: str
    acquired_at: float  # [s] wall clock (time.time)
    expires_in_s: float  # [s] from now, unless renewed


class LeaseManager:
    """Thread-safe view of the class queue's slot as the single operator lease.

    ``queue_config`` sets the slot rules (default: ``QueueConfig`` with ``lease_ttl_s=ttl_s``);
    ``clock`` is the wall clock [s] the queue runs on. ``self.queue`` is the ``ClassQueue``.
    """

    def __init__(
        self,
        ttl_s: float,
        *,
        lecturer_token: str | None = None,
        clock: Callable[[], float] = time.time,
        queue_config: QueueConfig | None = None,
    ) -> None:
        from .classroom.queue import ClassQueue, QueueConfig

        if not ttl_s > 0:
            raise ValueError(f"ttl_s must be > 0, got {ttl_s}")
        self.ttl_s = float(ttl_s)
        if queue_config is None:
            queue_config = QueueConfig(lease_ttl_s=self.ttl_s)
        self.queue: ClassQueue = ClassQueue(
            queue_config, lecturer_token=lecturer_token or None, clock=clock
        )

    def _lease(self, slot: Slot) -> Lease:
        now = self.queue.clock()
        if slot.lecturer:
            left = math.inf
        elif slot.phase == "offered":
            left = max(0.0, slot.deadline - now)
        else:
            left = max(0.0, slot.last_seen + self.queue.config.lease_ttl_s - now)
        return Lease(slot.name, slot.started_at or slot.offered_at, min(left, 1e9))

    # --- queries -------------------------------------------------------------------------
    def current(self) -> Lease | None:
        """The live lease, or None when free (an expired lease counts as free)."""
        slot = self.queue.holder()
        return None if slot is None else self._lease(slot)

    def is_lecturer(self, token: str | None) -> bool:
        """True when ``token`` is the configured lecturer token."""
        return self.queue.is_lecturer(token)

    # --- changes -------------------------------------------------------------------------
    def acquire(
        self, name: str, token: str | None = None, code: str | None = None, tab: str | None = None
    ) -> tuple[str, Lease]:
        """Take the free lease for ``name``; the current holder (by token) just renews it.

        Raises ``LeaseError("conflict")`` naming the holder when someone else holds it or the
        queue is not empty.
        """
        new_token, slot = self.queue.acquire(name, token, code, tab)
        return new_token, self._lease(slot)

    def heartbeat(self, token: str | None) -> Lease:
        """Renew the lease held with ``token``."""
        return self._lease(self.queue.heartbeat(token))

    def release(self, token: str | None) -> str:
        """Give the lease back (its holder) or revoke it (the lecturer). Returns the holder."""
        return self.queue.release(token)

    def require(self, token: str | None) -> str:
        """Check that ``token`` may operate (the holder, or the lecturer); returns the name."""
        return self.queue.operator(token)
