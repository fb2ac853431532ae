"""The status room: the loop's status as the server shows it, with one shape alive or dead.

Owns the short cache of ``loop.status()`` (it is not free: timing percentiles) and the one
rule for a dead loop: the status (``controlcore.loop_handle.LoopStatus``, the same keys alive
or dead) says ``alive: False``, ``mode: FAULT`` and the reason; every command answers
503 ``{"code": "loop_down"}`` (:meth:`Status.require_alive`). Reset respawns the loop, which
re-applies the controller, gains and reference last applied.

May import: controlcore.loop_handle, server.errors.
"""

from __future__ import annotations

import time
from typing import Any

from controlcore.loop_handle import LoopHandle

from .errors import LabError

__all__ = ["Status", "LOOP_DOWN"]

LOOP_DOWN = "loop_down"
_CACHE_S = 0.05  # [s] a status younger than this is served from the cache


class Status:
    """Cached loop status as a JSON-ready dict (see the module docstring). Thread-safe."""

    def __init__(self, loop: LoopHandle) -> None:
        self.loop = loop
        self._cache: tuple[float, dict[str, Any], Any] | None = None

    @property
    def alive(self) -> bool:
        return self.loop.alive

    def changed(self) -> None:
        """Forget the cached status (after a command)."""
        self._cache = None

    def get(self, *, fresh: bool = False) -> dict[str, Any]:
        """The status, cached for ``_CACHE_S`` unless the loop's status version moved (an
        E-STOP through the rig core's listener changes the mode without a command here)."""
        now = time.monotonic()
        cached = self._cache
        versioned = getattr(self.loop, "status_version", None)
        version = versioned() if versioned is not None else None
        if fresh or cached is None or now - cached[0] >= _CACHE_S or cached[2] != version:
            cached = (now, self.loop.status().to_dict(), version)
            self._cache = cached
        return cached[1]

    def quick(self) -> dict[str, Any]:
        """The loop's status without waiting for it (``LoopHandle.quick_status``): shared
        memory and what was last known; ``stalled`` when no cycle ran for a while."""
        quick = getattr(self.loop, "quick_status", None)
        return quick().to_dict() if quick is not None else self.get()

    def require_alive(self) -> None:
        """Raise 503 loop_down when the loop is not running."""
        if not self.alive:
            reason = self.get(fresh=True)["reason"]
            raise LabError(
                503,
                LOOP_DOWN,
                f"the control loop is down ({reason}); POST /api/reset restarts it",
                None,
                reason=reason,
            )
