"""A single-writer, many-reader ring buffer of sample rows, optionally in shared memory.

The loop appends one float64 row per cycle; readers in other threads (or processes, when the
buffer lives in ``multiprocessing.shared_memory``) copy what is new without any lock: the writer
fills a row, then publishes it by bumping the 64-bit write counter. A reader checks the counter
again after copying and drops rows the writer may have overwritten meanwhile, so it never
returns a torn row; a reader that fell behind by more than the capacity sees a gap (the
returned first sequence number is larger than the one it asked for).
"""

from __future__ import annotations

from multiprocessing import shared_memory

import numpy as np
import numpy.typing as npt

__all__ = ["SampleRing"]

_HEADER = 8  # bytes: int64 rows written
_MARGIN = 4  # rows kept away from the writer's position


class SampleRing:
    def __init__(
        self,
        capacity: int,
        width: int,
        *,
        shared: bool = False,
        attach_name: str | None = None,
    ) -> None:
        if capacity < 2 * _MARGIN or width < 1:
            raise ValueError("capacity must be >= 8 rows and width >= 1")
        self.capacity = int(capacity)
        self.width = int(width)
        nbytes = _HEADER + self.capacity * self.width * 8
        self._shm: shared_memory.SharedMemory | None = None
        self._owner = attach_name is None
        if attach_name is not None:
            self._shm = shared_memory.SharedMemory(name=attach_name)
            # The segment's owner and its spawned children share one resource tracker, so
            # the attach needs no unregister here (the owner's unlink clears the entry).
            buf = self._shm.buf
        elif shared:
            self._shm = shared_memory.SharedMemory(create=True, size=nbytes)
            buf = self._shm.buf
        else:
            buf = bytearray(nbytes)
        self._count = np.ndarray((1,), dtype=np.int64, buffer=buf, offset=0)
        self._rows = np.ndarray(
            (self.capacity, self.width), dtype=np.float64, buffer=buf, offset=_HEADER
        )
        if self._owner:
            self._count[0] = 0

    @classmethod
    def attach(cls, shm_name: str, capacity: int, width: int) -> SampleRing:
        """Open a ring another process created with ``shared=True``."""
        return cls(capacity, width, attach_name=shm_name)

    @property
    def shm_name(self) -> str | None:
        return self._shm.name if self._shm is not None else None

    @property
    def seq(self) -> int:
        """Rows written so far (the next row's sequence number)."""
        return int(self._count[0])

    # --- writer (the loop) ----------------------------------------------------------------
    def append(self, row: npt.ArrayLike) -> int:
        """Real-time path: copy one row in and publish it. Returns its sequence number."""
        n = int(self._count[0])
        self._rows[n % self.capacity] = row
        self._count[0] = n + 1
        return n

    # --- readers ----------------------------------------------------------------------------
    def read_since(self, seq: int, max_rows: int | None = None) -> tuple[np.ndarray, int]:
        """Rows with sequence numbers ≥ seq that are still held, and the next sequence number.

        Returns ``(rows, next_seq)``; the first row's number is ``next_seq - len(rows)``, which
        is larger than ``seq`` when the reader fell behind and rows were lost.
        """
        written = int(self._count[0])
        start = max(int(seq), written - self.capacity + _MARGIN, 0)
        if max_rows is not None:
            written = min(written, start + max_rows)
        if start >= written:
            return np.empty((0, self.width)), max(written, int(seq))
        a, b = start % self.capacity, written % self.capacity
        if a < b:
            out = self._rows[a:b].copy()
        else:
            out = np.concatenate((self._rows[a:], self._rows[:b]))
        # Drop rows overwritten while we copied.
        now = int(self._count[0])
        safe_from = now - self.capacity + _MARGIN
        if safe_from > start:
            out = out[safe_from - start :]
        return out, written

    def latest(self) -> np.ndarray | None:
        n = int(self._count[0])
        if n == 0:
            return None
        return self._rows[(n - 1) % self.capacity].copy()

    def close(self) -> None:
        if self._shm is not None:
            # Drop our views before closing the mapping.
            self._count = np.zeros(1, dtype=np.int64)
            self._rows = np.zeros((self.capacity, self.width))
            self._shm.close()
            if self._owner:
                try:
                    self._shm.unlink()
                except FileNotFoundError:
                    pass
            self._shm = None
