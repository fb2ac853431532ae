"""The status room: the loop's status as the server shows it, alive or dead, with the same keys.

Owns the short cache of ``loop.status()`` (it is not free: timing percentiles), the last
status seen while the loop was alive (its controller, gains and reference are what Reset
restores after the loop process died), and the one rule for a dead loop: the status says
``mode: FAULT`` with the reason and ``alive: False``; every command answers
503 ``{"code": "loop_down"}`` (:meth:`Status.require_alive`).

May import: controlcore (loop), server.errors.
"""

from __future__ import annotations

import threading
import time
from typing import Any

from .errors import LabError

__all__ = ["Status", "STATUS_KEYS", "LOOP_DOWN"]

LOOP_DOWN = "loop_down"
#: The keys every status has, whether the loop is alive or not.
STATUS_KEYS = (
    "alive", "mode", "reason", "controller", "reference", "timing", "transitions", "run",
    "backend", "backend_error", "limits", "t", "virtual_time",
)  # fmt: skip
_EMPTY: dict[str, Any] = {
    "mode": "FAULT",
    "reason": "",
    "controller": {"name": "", "gains": {}},
    "reference": {"kind": "step", "amplitude": 0.0},
    "timing": {},
    "transitions": [],
    "run": {},
    "backend": {},
    "backend_error": "",
    "limits": {},
    "t": None,
    "virtual_time": False,
}
_CACHE_S = 0.05  # [s] a status younger than this is served from the cache


class Status:
    """Cached loop status with one shape (see the module docstring). Thread-safe."""

    def __init__(self, loop: Any) -> None:
        self.loop = loop
        self._lock = threading.Lock()
        self._cache: tuple[float, dict[str, Any]] | None = None
        self._last_live: dict[str, Any] = dict(_EMPTY)
        self.down_reason = ""

    @property
    def alive(self) -> bool:
        return bool(self.loop.alive)

    def changed(self) -> None:
        """Forget the cached status (after a command)."""
        self._cache = None

    def get(self, *, fresh: bool = False) -> dict[str, Any]:
        now = time.monotonic()
        cached = self._cache
        if not fresh and cached is not None and now - cached[0] < _CACHE_S:
            return cached[1]
        status = self._read()
        self._cache = (now, status)
        return status

    def _read(self) -> dict[str, Any]:
        if self.alive:
            try:
                raw = self.loop.status()
            except Exception as exc:  # noqa: BLE001 - a loop dying under the call
                if self.alive:
                    raise
                self.down_reason = self.down_reason or f"the control loop died ({exc})"
            else:
                if self.alive:
                    status = {**_EMPTY, **raw, "alive": True}
                    with self._lock:
                        self._last_live = status
                    self.down_reason = ""
                    return status
        return self._dead()

    def _dead(self) -> dict[str, Any]:
        with self._lock:
            last = dict(self._last_live)
        reason = self.down_reason or self.loop_reason()
        self.down_reason = reason
        return {**last, "alive": False, "mode": "FAULT", "reason": reason, "timing": {}}

    def loop_reason(self) -> str:
        """Why the loop is down, from the loop itself when it says."""
        try:
            said = self.loop.status().get("reason", "")
        except Exception:  # noqa: BLE001 - nothing left to ask
            said = ""
        return said or "the control loop process is not running"

    @property
    def last_live(self) -> dict[str, Any]:
        """The last status read while the loop was alive (controller, reference...)."""
        with self._lock:
            return dict(self._last_live)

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
