"""The operator lease: at most one caller may change the rig at a time.

Anyone may watch and anyone may hit e-stop. Changing anything needs the lease: ``acquire``
returns a bearer token that stays valid while it is renewed (``heartbeat``) at least every
``ttl_s`` seconds. A lecturer token from the settings may revoke a lease held by someone else.
Tokens are compared in constant time; only their holder ever sees them.
"""

from __future__ import annotations

import hmac
import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

__all__ = ["Lease", "LeaseManager", "LeaseError"]


class LeaseError(Exception):
    """A lease rule was broken.

    ``code``: ``"conflict"`` (someone else holds it, 409), ``"unauthorized"`` (no token, 401),
    ``"forbidden"`` (a token that is not the current lease, 403).
    """

    def __init__(self, code: str, message: str, holder: str | None = None) -> None:
        super().__init__(message)
        self.code = code
        self.message = message
        self.holder = holder


@dataclass(frozen=True)
class Lease:
    """A snapshot of the current lease (without its token)."""

    holder: str
    acquired_at: float  # [s] wall clock (time.time)
    expires_in_s: float  # [s] from now


@dataclass
class _Held:
    holder: str
    token: str
    acquired_wall: float
    expires_mono: float


class LeaseManager:
    """Thread-safe holder of the single operator lease."""

    def __init__(
        self,
        ttl_s: float,
        *,
        lecturer_token: str | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not ttl_s > 0:
            raise ValueError(f"ttl_s must be > 0, got {ttl_s}")
        self.ttl_s = float(ttl_s)
        self._lecturer = lecturer_token or None
        self._clock = clock
        self._lock = threading.Lock()
        self._held: _Held | None = None

    # --- queries -------------------------------------------------------------------------
    def current(self) -> Lease | None:
        """The live lease, or None when free (an expired lease counts as free)."""
        with self._lock:
            held = self._live()
            if held is None:
                return None
            return Lease(
                held.holder, held.acquired_wall, max(0.0, held.expires_mono - self._clock())
            )

    def is_lecturer(self, token: str | None) -> bool:
        """True when ``token`` is the configured lecturer token."""
        return bool(token and self._lecturer and hmac.compare_digest(token, self._lecturer))

    # --- changes -------------------------------------------------------------------------
    def acquire(self, name: str, token: str | None = None) -> tuple[str, Lease]:
        """Take the free lease for ``name``; the current holder (by token) just renews it.

        Raises ``LeaseError("conflict")`` naming the holder when someone else holds it.
        """
        with self._lock:
            held = self._live()
            now = self._clock()
            if held is not None:
                if token and hmac.compare_digest(token, held.token):
                    held.holder = name
                    held.expires_mono = now + self.ttl_s
                    return held.token, Lease(held.holder, held.acquired_wall, self.ttl_s)
                raise LeaseError(
                    "conflict", f"the lease is held by {held.holder!r}", holder=held.holder
                )
            new = _Held(name, secrets.token_urlsafe(24), time.time(), now + self.ttl_s)
            self._held = new
            return new.token, Lease(new.holder, new.acquired_wall, self.ttl_s)

    def heartbeat(self, token: str | None) -> Lease:
        """Renew the lease held with ``token``."""
        with self._lock:
            held = self._check(token)
            held.expires_mono = self._clock() + self.ttl_s
            return Lease(held.holder, held.acquired_wall, self.ttl_s)

    def release(self, token: str | None) -> str:
        """Give the lease back (its holder) or revoke it (the lecturer). Returns the holder."""
        with self._lock:
            held = self._live()
            if self.is_lecturer(token):
                self._held = None
                return held.holder if held else ""
            held = self._check(token)
            self._held = None
            return held.holder

    def require(self, token: str | None) -> str:
        """Check that ``token`` is the live lease; returns the holder's name."""
        with self._lock:
            return self._check(token).holder

    # --- internals (lock held) -----------------------------------------------------------
    def _live(self) -> _Held | None:
        held = self._held
        if held is not None and self._clock() >= held.expires_mono:
            self._held = held = None
        return held

    def _check(self, token: str | None) -> _Held:
        held = self._live()
        if not token:
            who = f" (held by {held.holder!r})" if held else ""
            raise LeaseError(
                "unauthorized",
                f"this call needs the operator lease{who}: POST /api/lease, then send "
                "'Authorization: Bearer <token>'",
                holder=held.holder if held else None,
            )
        if held is None:
            raise LeaseError("forbidden", "no lease is held (it expired or was revoked)")
        if not hmac.compare_digest(token, held.token):
            raise LeaseError(
                "forbidden", f"the lease is held by {held.holder!r}", holder=held.holder
            )
        return held
