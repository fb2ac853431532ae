"""``RateLimit``: a token bucket per client address, for the calls anyone may make (joins).

Bounded in memory: at most ``max_keys`` addresses are tracked; the least recently seen one is
forgotten first (a flood of addresses can only reset buckets, never grow the table).
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable

__all__ = ["RateLimit"]


class RateLimit:
    """``burst`` calls at once per key, then ``rate_per_s`` [1/s]. Thread-safe."""

    def __init__(
        self,
        rate_per_s: float,
        burst: int,
        *,
        max_keys: int = 4096,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not rate_per_s > 0 or burst < 1:
            raise ValueError("rate_per_s must be > 0 and burst >= 1")
        self.rate_per_s = float(rate_per_s)
        self.burst = float(burst)
        self.max_keys = int(max_keys)
        self.clock = clock
        self._lock = threading.Lock()
        self._buckets: collections.OrderedDict[str, tuple[float, float]] = (
            collections.OrderedDict()
        )  # key -> (tokens, at [s])

    def take(self, key: str) -> float:
        """Spend one call for ``key``: 0.0 if allowed, else the wait [s] until one is."""
        now = self.clock()
        with self._lock:
            tokens, at = self._buckets.pop(key, (self.burst, now))
            tokens = min(self.burst, tokens + (now - at) * self.rate_per_s)
            if tokens >= 1.0:
                self._buckets[key] = (tokens - 1.0, now)
                wait = 0.0
            else:
                self._buckets[key] = (tokens, now)
                wait = (1.0 - tokens) / self.rate_per_s
            while len(self._buckets) > self.max_keys:
                self._buckets.popitem(last=False)
            return wait
