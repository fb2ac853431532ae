"""The rig core's side of the bus: one publish per frame, whatever the audience.

A thread of its own (``flexlab-bus``) runs an asyncio loop with the NATS connection. The pump
hands it each batch of rows (:meth:`BusPublisher.publish_rows`: a deque append and a wake-up,
never a wait); the thread encodes the frame (the ``WS /api/stream`` frame), derives the scene
pose at ``scene_hz``, publishes the state at 10 Hz and on every mode change, the events
found by comparing states, and answers snapshot requests with the last value of each.

A dead bus never slows the pump: frames wait in a bounded queue (oldest dropped, counted);
while disconnected they are dropped and counted, not buffered (a viewer wants now, not the
last ten seconds); the client reconnects by itself, and the frame ``seq`` numbers jump by the
frames lost.
"""

from __future__ import annotations

import asyncio
import collections
import json
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import nats
import numpy as np
from nats.errors import Error as NatsError

from ..stream import encode_frame_body
from .events import state_events
from .messages import dumps, scene_message
from .subjects import Subjects

__all__ = ["BusPublisher", "PublisherStats", "SceneLayout"]

log = logging.getLogger("flexlab.bus")

STATE_PERIOD_S = 0.1  # [s] the state's publish period (10 Hz)
RECENT_EVENTS = 50  # events kept for a late joiner's snapshot
_RETRY_S = 0.25  # [s] between connection attempts (and nats-py's reconnect wait)


@dataclass(frozen=True)
class SceneLayout:
    """Where the pose's inputs are in a row, and the arm [m] from the axis to the tip."""

    t: int
    hub_angle: int
    reference: int
    tip_deflection: int
    modal: slice
    mode: int
    arm_m: float

    @classmethod
    def of(cls, schema: Any, arm_m: float) -> SceneLayout:
        ix = schema.index
        return cls(ix["t"], ix["hub_angle"], ix["reference"], ix["tip_deflection"],
                   schema.modal_slice, ix["mode"], float(arm_m))  # fmt: skip


@dataclass
class PublisherStats:
    """Counters (``GET /api/bus``, the benchmark)."""

    connected: bool = False
    frames: int = 0  # frames made by the pump (the last seq)
    frames_published: int = 0
    frames_dropped: int = 0  # queue full or bus down
    states_published: int = 0
    events_published: int = 0
    scenes_published: int = 0
    messages_dropped: int = 0  # state/events/scene not sent (bus down)
    reconnects: int = 0
    snapshots_served: int = 0
    errors: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["errors"] = self.errors[-5:]
        return d


class BusPublisher:
    """Publishes the rig's streams on NATS (see the module docstring). Thread-safe feeds."""

    def __init__(
        self,
        url: str,
        *,
        user: str | None,
        password: str | None,
        subjects: Subjects,
        fields: list[str],
        schema_json: dict[str, Any],
        scene: SceneLayout,
        state_source: Callable[[], dict[str, Any]],
        queue_source: Callable[[], tuple[int, dict[str, Any]]] | None = None,
        scene_hz: float = 30.0,
        queue_frames: int = 64,
    ) -> None:
        self.url = url
        self._user = user
        self._password = password
        self.subjects = subjects
        self._fields_json = json.dumps(list(fields))
        self._schema_json = schema_json
        self._scene = scene
        self._state_source = state_source
        self._queue_source = queue_source
        self._scene_period_s = 1.0 / scene_hz
        self.queue_frames = int(queue_frames)
        self.stats = PublisherStats()
        self._frames: collections.deque[tuple[int, np.ndarray, int]] = collections.deque()
        self._frame_seq = 0
        self._aio: asyncio.AbstractEventLoop | None = None
        self._wake: asyncio.Event | None = None
        self._poke: asyncio.Event | None = None
        self._nc: Any = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._closing = False
        # last values (the snapshot) and sequence counters
        self._state_seq = 0
        self._event_seq = 0
        self._scene_seq = 0
        self._last_state: dict[str, Any] | None = None
        self._last_scene: dict[str, Any] | None = None
        self._recent: collections.deque[dict[str, Any]] = collections.deque(maxlen=RECENT_EVENTS)
        self._last_scene_at = -1.0
        self._last_mode: float | None = None
        self._queue_version: int | None = None
        #: Called with each event as published (bus thread; must not block): Foxglove's log.
        self.event_listeners: list[Callable[[dict[str, Any]], None]] = []

    # --- lifecycle ---------------------------------------------------------------------------
    def start(self, timeout_s: float = 5.0) -> None:
        """Start the thread; wait (bounded) for the first connection, then return either way
        (the thread keeps trying: the rig never waits for its bus)."""
        self._thread = threading.Thread(target=self._run, name="flexlab-bus", daemon=True)
        self._thread.start()
        self._ready.wait(timeout_s)

    def close(self, timeout_s: float = 3.0) -> None:
        self._closing = True
        aio = self._aio
        if aio is not None and not aio.is_closed():
            try:
                aio.call_soon_threadsafe(self._wake_all)
            except RuntimeError:
                pass
        if self._thread is not None:
            self._thread.join(timeout_s)

    def _wake_all(self) -> None:
        for ev in (self._wake, self._poke):
            if ev is not None:
                ev.set()

    # --- the pump's side (any thread; never blocks) -----------------------------------------
    def publish_rows(self, rows: np.ndarray, first_sample: int) -> None:
        """Queue one frame (the rows the pump read this tick). Never blocks, never raises."""
        if rows.shape[0] == 0:
            return
        self._frame_seq += 1
        self.stats.frames = self._frame_seq
        frames = self._frames
        if len(frames) >= self.queue_frames:
            try:
                frames.popleft()
                self.stats.frames_dropped += 1
            except IndexError:
                pass
        frames.append((self._frame_seq, rows, first_sample))
        aio, wake = self._aio, self._wake
        if aio is not None and wake is not None:
            try:
                aio.call_soon_threadsafe(wake.set)
            except RuntimeError:  # closing
                pass

    # --- the bus thread -------------------------------------------------------------------
    def _run(self) -> None:
        try:
            asyncio.run(self._main())
        except Exception:  # noqa: BLE001 - logged; the rig runs on without its bus
            log.exception("the bus publisher stopped")

    async def _main(self) -> None:
        self._aio = asyncio.get_running_loop()
        self._wake = asyncio.Event()
        self._poke = asyncio.Event()
        tasks = [
            asyncio.create_task(self._connect()),
            asyncio.create_task(self._send_frames()),
            asyncio.create_task(self._send_state()),
        ]
        while not self._closing:
            await asyncio.sleep(0.1)  # the close flag; every other wait is an event
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        nc = self._nc
        if nc is not None:
            try:
                await asyncio.wait_for(nc.drain(), 1.0)
            except Exception:  # noqa: BLE001 - shutting down
                pass

    async def _connect(self) -> None:
        async def disconnected() -> None:
            self.stats.connected = False
            if not self._closing:
                log.warning("bus disconnected; frames are dropped until it is back")

        async def reconnected() -> None:
            self.stats.connected = True
            self.stats.reconnects += 1
            log.info("bus reconnected")

        async def error(exc: Exception) -> None:
            self.stats.errors.append(f"{type(exc).__name__}: {exc}")
            del self.stats.errors[:-20]

        while not self._closing:
            try:
                self._nc = await nats.connect(
                    servers=[self.url],
                    user=self._user,
                    password=self._password,
                    name="flexlab-rig",
                    allow_reconnect=True,
                    max_reconnect_attempts=-1,
                    reconnect_time_wait=_RETRY_S,
                    connect_timeout=1,
                    ping_interval=2,
                    max_outstanding_pings=2,
                    pending_size=2 * 1024 * 1024,
                    disconnected_cb=disconnected,
                    reconnected_cb=reconnected,
                    error_cb=error,
                )
            except Exception as exc:  # noqa: BLE001 - a bus not up yet: try again
                await error(exc)
                await asyncio.sleep(_RETRY_S)
                continue
            await self._nc.subscribe(self.subjects.snapshot, cb=self._answer_snapshot)
            self.stats.connected = True
            self._ready.set()
            return

    def _online(self) -> bool:
        nc = self._nc
        return nc is not None and nc.is_connected

    async def _pub(self, subject: str, payload: bytes) -> bool:
        if not self._online():
            return False
        try:
            await self._nc.publish(subject, payload)
        except (NatsError, OSError):  # the buffer is full or the connection just went
            return False
        return True

    async def _send_frames(self) -> None:
        frames, wake = self._frames, self._wake
        assert wake is not None
        while True:
            await wake.wait()
            wake.clear()
            while frames:
                seq, rows, first = frames.popleft()
                body = encode_frame_body(self._fields_json, rows, first, 1)
                if body is None:
                    continue
                if await self._pub(self.subjects.samples, f'{{"seq": {seq}{body}'.encode()):
                    self.stats.frames_published += 1
                else:
                    self.stats.frames_dropped += 1
                await self._scene_and_mode(rows)

    async def _scene_and_mode(self, rows: np.ndarray) -> None:
        lay = self._scene
        last = rows[-1]
        mode = float(last[lay.mode])
        if self._last_mode is not None and np.any(rows[:, lay.mode] != self._last_mode):
            assert self._poke is not None
            self._poke.set()  # a mode change: the state and its event now, not in 100 ms
        self._last_mode = mode
        now = time.monotonic()
        if now - self._last_scene_at < self._scene_period_s:
            return
        self._last_scene_at = now
        self._scene_seq += 1
        msg = scene_message(
            self._scene_seq, float(last[lay.t]), float(last[lay.hub_angle]),
            float(last[lay.reference]), [float(v) for v in last[lay.modal]],
            float(last[lay.tip_deflection]), lay.arm_m,
        )  # fmt: skip
        self._last_scene = msg
        if await self._pub(self.subjects.scene, dumps(msg)):
            self.stats.scenes_published += 1
        else:
            self.stats.messages_dropped += 1

    async def _send_state(self) -> None:
        poke = self._poke
        assert poke is not None
        while True:
            try:
                await asyncio.wait_for(poke.wait(), STATE_PERIOD_S)
            except TimeoutError:
                pass
            poke.clear()
            try:
                await self._state_once()
            except Exception:  # noqa: BLE001 - the next turn tries again
                log.exception("publishing the state failed")

    async def _state_once(self) -> None:
        state = self._state_source()
        events = state_events(self._last_state, state)
        if self._queue_source is not None:
            version, snapshot = self._queue_source()
            if self._queue_version is not None and version != self._queue_version:
                events.append({"kind": "queue", "queue": snapshot})
            self._queue_version = version
        self._state_seq += 1
        self._last_state = state
        if await self._pub(self.subjects.state, dumps({"seq": self._state_seq, **state})):
            self.stats.states_published += 1
        else:
            self.stats.messages_dropped += 1
        for e in events:
            await self.event(e)

    async def event(self, event: dict[str, Any]) -> None:
        """Publish one event (bus thread), numbered and timed, and keep it for late joiners."""
        self._event_seq += 1
        msg = {"seq": self._event_seq, "wall_time": time.time(), **event}
        self._recent.append(msg)
        for listener in self.event_listeners:
            listener(msg)
        if await self._pub(self.subjects.events, dumps(msg)):
            self.stats.events_published += 1
        else:
            self.stats.messages_dropped += 1

    def snapshot(self) -> dict[str, Any]:
        """The last value of every stream: what a late joiner starts from."""
        return {
            "state": self._last_state,
            "scene": self._last_scene,
            "events": list(self._recent),
            "samples_seq": self._frame_seq,
            "schema": self._schema_json,
        }

    async def _answer_snapshot(self, msg: Any) -> None:
        try:
            await msg.respond(dumps(self.snapshot()))
            self.stats.snapshots_served += 1
        except Exception as exc:  # noqa: BLE001 - one reply lost; the asker retries
            self.stats.errors.append(f"snapshot: {exc}")
