"""Timing statistics of a control loop, shared between the loop and its readers.

One row per cycle in a ``SampleRing`` (in shared memory for a ``LoopProcess``), so percentiles
and the real-time factor are computed by whoever asks, never by the loop's thread.
"""

from __future__ import annotations

import numpy as np

from .ring import SampleRing

__all__ = ["LoopStats"]

_STATS_WINDOW = 60_000  # cycles kept for the timing percentiles (60 s at 1 kHz)
_RTF_WINDOW = 1000  # cycles over which the real-time factor is measured


class LoopStats:
    """Rolling timing statistics of the last cycles, one row per cycle in a ``SampleRing``.

    Row: (period error [s], execution time [s], cycles so far, overruns so far, status
    version = commands applied + supervisor transitions, cycle start [s, monotonic], cycles
    without a fresh reading so far, such cycles in a row at this one). The
    version tells a reader whether the rest of the status can have changed without asking the
    loop. The loop writes; any thread — or, with ``shared=True``, any process — summarises, so
    a ``LoopProcess`` parent computes the percentiles itself instead of making the loop's
    process hold its GIL for them (over 60,000 cycles they take milliseconds).
    """

    WIDTH = 8

    def __init__(self, shared: bool = False, ring: SampleRing | None = None) -> None:
        self.ring = ring or SampleRing(_STATS_WINDOW + 8, self.WIDTH, shared=shared)
        self._row = np.zeros(self.WIDTH)
        self._overruns = 0
        self._stale = 0

    @classmethod
    def attach(cls, shm_name: str) -> LoopStats:
        return cls(ring=SampleRing.attach(shm_name, _STATS_WINDOW + 8, cls.WIDTH))

    def record(
        self,
        period_error: float,
        exec_time: float,
        overran: bool,
        version: int,
        start: float,
        stale_in_a_row: int = 0,
    ) -> None:
        """One cycle; ``stale_in_a_row``: cycles in a row (this one included) whose reading
        was not fresh (0: fresh)."""
        self._overruns += overran
        self._stale += stale_in_a_row > 0
        row = self._row
        row[0] = period_error
        row[1] = exec_time
        row[2] = self.ring.seq + 1
        row[3] = self._overruns
        row[4] = version
        row[5] = start
        row[6] = self._stale
        row[7] = stale_in_a_row
        self.ring.append(row)

    def version(self) -> int:
        """Status version of the newest cycle (-1 before the first)."""
        row = self.ring.latest()
        return -1 if row is None else int(row[4])

    def latest_start(self) -> float | None:
        """Start of the newest cycle [s, monotonic clock, shared by every process]."""
        row = self.ring.latest()
        return None if row is None else float(row[5])

    def summary(self, rate_hz: float) -> dict[str, float]:
        rows, cycles = self.ring.read_since(self.ring.seq - _STATS_WINDOW)
        out: dict[str, float] = {
            "rate_hz": rate_hz,
            "cycles": int(rows[-1, 2]) if len(rows) else cycles,
            "overruns": int(rows[-1, 3]) if len(rows) else 0,
            # Cycles without a fresh reading (ridden through), and the longest such spell in
            # the window [s]: late or lost frames of a serial link.
            "stale_cycles": int(rows[-1, 6]) if len(rows) else 0,
            "stale_max_s": float(rows[:, 7].max()) / rate_hz if len(rows) else 0.0,
        }
        for key, col in (("period_error", np.abs(rows[:, 0])), ("exec_time", rows[:, 1])):
            p50, p99, top = (
                (*np.percentile(col, (50, 99)), col.max()) if len(rows) else (0.0, 0.0, 0.0)
            )
            out[f"{key}_p50_s"] = float(p50)
            out[f"{key}_p99_s"] = float(p99)
            out[f"{key}_max_s"] = float(top)
        return out

    def realtime_factor(self, dt: float) -> float:
        """Loop seconds per wall second over the last ``_RTF_WINDOW`` cycles (0 before two)."""
        rows, _ = self.ring.read_since(self.ring.seq - _RTF_WINDOW)
        if len(rows) < 2 or rows[-1, 5] <= rows[0, 5]:
            return 0.0
        return float((len(rows) - 1) * dt / (rows[-1, 5] - rows[0, 5]))

    def close(self) -> None:
        self.ring.close()
