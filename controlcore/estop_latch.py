"""The E-STOP latch: a few numbers in shared memory that any process of the rig may press and
the loop reads at the top of every cycle, before anything is written to the rig.

Why shared memory and not a command: a command waits behind other commands (a pipe, a lock, a
request queue); a press here costs one store, and the loop sees it at its next cycle start
(≤ 1 period at 1 kHz) whatever the presser's process is doing afterwards.

Protocol (one writer per slot, plain aligned 8-byte stores, which x86-64 and arm64 make atomic
and keep in order for a reader in another process):

- a presser increments ``press`` (two pressers racing both wait for the larger count: either
  count, once applied, means the loop is in ESTOP);
- the loop, in the cycle that sees ``press > applied``, goes to ESTOP, writes that cycle's row
  (torque 0), then stores ``applied_at`` (monotonic [s], after the row was published),
  ``applied_seq`` (that row's ring sequence number) and last ``applied``;
- a presser waits until ``applied >= its press`` and reads the other two;
- ``killed``: a presser that got no answer within its deadline killed the loop process to enforce
  the stop (the loop's handle then records the death as an e-stop, not a crash);
- ``pid``: the loop process that serves the latch (0: none), for that kill;
- ``beat_at`` / ``mode``: stamped by the loop every cycle (its start [s, monotonic] and the
  supervisor's mode number), so the listener can tell the rig core's health — alive, stalled —
  without the web tier.
"""

from __future__ import annotations

import ctypes
import time
from typing import Any

__all__ = ["EstopLatch", "Press"]

_PRESS, _APPLIED, _APPLIED_AT, _APPLIED_SEQ, _KILLED, _PID, _PRESSED_AT, _BEAT_AT, _MODE = range(9)
_SLOTS = 10
_POLL_S = 2e-4  # a presser's bounded poll: a fifth of a loop period


class Press:
    """What one press came to: applied by the loop (``applied_at`` [s, monotonic], ``seq``),
    or not within the wait (``applied`` False)."""

    __slots__ = ("number", "applied", "applied_at", "seq")

    def __init__(self, number: int, applied: bool, applied_at: float, seq: int) -> None:
        self.number, self.applied, self.applied_at, self.seq = number, applied, applied_at, seq


class EstopLatch:
    """Build it in the parent with a multiprocessing context; hand it to children as a
    ``Process`` argument (it pickles as its shared array)."""

    def __init__(self, ctx: Any) -> None:
        self._a = ctx.RawArray(ctypes.c_double, _SLOTS)

    def __getstate__(self) -> dict[str, Any]:
        return {"_a": self._a}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self._a = state["_a"]

    # --- pressers ------------------------------------------------------------------------
    def press(self) -> int:
        """Ask for an E-STOP; returns this press's number (to wait on)."""
        a = self._a
        n = int(a[_PRESS]) + 1
        a[_PRESSED_AT] = time.monotonic()
        a[_PRESS] = float(n)
        return n

    def applied(self, number: int) -> Press | None:
        """The press ``number`` as applied by the loop, or None if not yet."""
        a = self._a
        if int(a[_APPLIED]) < number:
            return None
        return Press(number, True, float(a[_APPLIED_AT]), int(a[_APPLIED_SEQ]))

    def wait(self, number: int, timeout_s: float) -> Press:
        """Block up to ``timeout_s`` (a bounded poll of shared memory) for press ``number``."""
        deadline = time.monotonic() + timeout_s
        while True:
            done = self.applied(number)
            if done is not None:
                return done
            if time.monotonic() >= deadline:
                return Press(number, False, float("nan"), -1)
            time.sleep(_POLL_S)

    def mark_killed(self) -> None:
        """Before a presser kills the unresponsive loop process: the kill is an e-stop."""
        self._a[_KILLED] = 1.0

    @property
    def killed(self) -> bool:
        return self._a[_KILLED] != 0.0

    @property
    def pid(self) -> int:
        """The loop process serving the latch (0: none)."""
        return int(self._a[_PID])

    @property
    def presses(self) -> int:
        return int(self._a[_PRESS])

    # --- the loop ------------------------------------------------------------------------
    def pending(self) -> int:
        """In the loop's cycle: the newest unapplied press number, else 0."""
        a = self._a
        n = int(a[_PRESS])
        return n if n > int(a[_APPLIED]) else 0

    def beat(self, started_at: float, mode: int) -> None:
        """In the loop's cycle: its start [s, monotonic] and the mode it ended in."""
        a = self._a
        a[_MODE] = float(mode)
        a[_BEAT_AT] = started_at

    def last_beat(self) -> tuple[float, int]:
        """([s, monotonic] of the newest cycle's start, 0 before any; its mode number)."""
        a = self._a
        return float(a[_BEAT_AT]), int(a[_MODE])

    def acknowledge(self, number: int, seq: int) -> None:
        """In the loop's cycle, after publishing the row (torque 0) that applied ``number``."""
        a = self._a
        a[_APPLIED_AT] = time.monotonic()
        a[_APPLIED_SEQ] = float(seq)
        a[_APPLIED] = float(number)  # last: a presser that sees it reads the two above

    # --- the loop's owner ----------------------------------------------------------------
    def settle(self) -> None:
        """Before a new loop process starts: presses made so far are settled (the Reset that
        led here is the operator's answer to them), and no kill is pending."""
        a = self._a
        a[_APPLIED] = a[_PRESS]
        a[_KILLED] = 0.0

    def serve(self, pid: int) -> None:
        """The loop process ``pid`` runs cycles and serves the latch (a press may kill it)."""
        self._a[_PID] = float(pid)

    def unserved(self, pid: int | None = None) -> None:
        """No loop process serves the latch any more (it died or was shut down); with ``pid``,
        only if that process is the one serving it (a late notice of an old death must not
        unserve its successor)."""
        if pid is None or int(self._a[_PID]) == pid:
            self._a[_PID] = 0.0
