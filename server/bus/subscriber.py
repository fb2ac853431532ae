"""A viewer of the bus in Python (edges, tests, benchmarks): subscribe-only, checks each message.

Connects with the viewer's credentials from ``GET /api/bus``, asks the snapshot (a late
joiner's first state, scene and events), then follows the four streams. A message that is
not its subject's shape is refused and counted (``malformed``), never handed on; a jump in a
stream's ``seq`` is counted as frames lost (``lost``).
"""

from __future__ import annotations

import asyncio
import collections
import json
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import nats

from .messages import MalformedMessage, check
from .subjects import PUBLIC_STREAMS

__all__ = ["BusViewer", "ViewerCounts"]


@dataclass
class ViewerCounts:
    """Per stream: messages accepted, refused as malformed, lost (seq gaps)."""

    received: collections.Counter[str] = field(default_factory=collections.Counter)
    malformed: collections.Counter[str] = field(default_factory=collections.Counter)
    lost: collections.Counter[str] = field(default_factory=collections.Counter)
    reasons: list[str] = field(default_factory=list)


class BusViewer:
    """Follows a rig's streams (see the module docstring)."""

    def __init__(
        self,
        bus: dict[str, Any],
        *,
        on_message: Callable[[str, dict[str, Any]], None] | None = None,
        keep: int = 10_000,
    ) -> None:
        self.bus = bus
        self.subjects: dict[str, str] = bus["subjects"]
        self.on_message = on_message
        self.counts = ViewerCounts()
        self.messages: dict[str, collections.deque[dict[str, Any]]] = {
            s: collections.deque(maxlen=keep) for s in PUBLIC_STREAMS
        }
        self.snapshot: dict[str, Any] | None = None
        self.fields: list[str] | None = None
        self._last_seq: dict[str, int] = {}
        self.nc: Any = None
        self.changed = asyncio.Event()

    async def connect(self, *, url: str | None = None, **options: Any) -> None:
        viewer = self.bus["viewer"]
        self.nc = await nats.connect(
            servers=[url or self.bus["url"]],
            user=viewer["user"],
            password=viewer["password"],
            name="flexlab-viewer",
            max_reconnect_attempts=-1,
            reconnect_time_wait=0.25,
            **options,
        )
        for stream in PUBLIC_STREAMS:
            await self.nc.subscribe(self.subjects[stream], cb=self._handler(stream))

    async def ask_snapshot(self, timeout_s: float = 2.0) -> dict[str, Any]:
        reply = await self.nc.request(self.subjects["snapshot"], b"", timeout=timeout_s)
        self.snapshot = json.loads(reply.data)
        schema = self.snapshot.get("schema") or {}
        cols = schema.get("columns")
        if isinstance(cols, list):
            self.fields = [c["name"] for c in cols]
        return self.snapshot

    def _handler(self, stream: str) -> Callable[[Any], Any]:
        async def handle(msg: Any) -> None:
            try:
                decoded = check(stream, msg.data, self.fields)
            except MalformedMessage as exc:
                self.counts.malformed[stream] += 1
                self.counts.reasons.append(f"{stream}: {exc}")
                del self.counts.reasons[:-50]
                self.changed.set()
                return
            seq = decoded["seq"]
            last = self._last_seq.get(stream)
            if last is not None and seq > last + 1:
                self.counts.lost[stream] += seq - last - 1
            self._last_seq[stream] = seq
            self.counts.received[stream] += 1
            self.messages[stream].append(decoded)
            if self.on_message is not None:
                self.on_message(stream, decoded)
            self.changed.set()

        return handle

    async def wait_until(self, predicate: Callable[[], bool], timeout_s: float) -> None:
        """Wait (bounded) until ``predicate()`` holds, re-checked at every message."""
        async def loop() -> None:
            while not predicate():
                self.changed.clear()
                await self.changed.wait()

        await asyncio.wait_for(loop(), timeout_s)

    async def close(self) -> None:
        if self.nc is not None:
            await self.nc.close()
