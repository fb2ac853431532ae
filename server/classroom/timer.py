"""The slot timer: one thread that wakes at the queue's next deadline (or when the queue
changes), advances it, and makes the rig safe when a slot ends (stop the run, then home)."""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

from .queue import Action, ClassQueue

__all__ = ["SlotTimer"]

log = logging.getLogger("flexlab.classroom")


class SlotTimer:
    """Runs ``queue.advance()`` at each deadline; hands the actions to ``act``."""

    def __init__(
        self,
        queue: ClassQueue,
        act: Callable[[Action], None],
        *,
        max_sleep_s: float = 5.0,
    ) -> None:
        self.queue = queue
        self.act = act
        self.max_sleep_s = max_sleep_s  # a bound on a wall-clock jump's effect, not a poll
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._main, name="flexlab-slots", daemon=True)

    def start(self) -> None:
        self.queue.listeners.append(self.kick)
        self.queue.wait_for_safe = True  # the handover gap now starts once the rig is safe
        self._thread.start()

    def kick(self) -> None:
        """Re-read the deadlines now (the queue changed)."""
        self._wake.set()

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)
        self.queue.wait_for_safe = False
        try:
            self.queue.listeners.remove(self.kick)
        except ValueError:
            pass

    def _main(self) -> None:
        while not self._stop.is_set():
            self._wake.clear()
            try:
                actions = self.queue.advance()
                for action in actions:
                    self.act(action)
                if actions:  # stopped and homed (or tried to, and logged why not)
                    self.queue.rig_safe()
            except Exception:  # noqa: BLE001 - the timer must outlive any one failure
                log.exception("slot timer step failed")
            deadline = self.queue.next_deadline()
            if deadline is None:
                wait = self.max_sleep_s
            else:
                # +1 ms: wake just after the deadline, not just before it
                wait = min(self.max_sleep_s, max(0.0, deadline - self.queue.clock()) + 0.001)
            self._wake.wait(wait)
