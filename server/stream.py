"""Websocket fan-out of the live samples: ``WS /api/stream``.

The lab's pump thread reads new rows from the loop's ring buffer a few dozen times a second and
calls :meth:`StreamHub.publish`. The hub hands them to the asyncio loop that serves the
websockets, encodes one frame per decimation factor in use (shared by every client with that
factor), and puts it in each client's bounded queue. Each client has its own sender task, so a
slow or stalled client only fills its own queue — its oldest frames are then dropped — and
never slows the loop, the pump or the other clients.

Frame (one JSON text message)::

    {"seq": 17, "first_sample": 120345, "decimate": 1,
     "fields": ["t", "hub_angle", ...], "samples": [[0.120345, 0.0012, ...], ...]}

When the control loop goes down every client is closed with code 1011 and the reason
(``"control loop down: ..."``), and new clients are closed the same way until Reset brings
it back; past ``stream_max_clients`` a client is closed with 1013 ``"too many clients"``. A
client that takes no frame for ``idle_s`` (``FLEXLAB_WS_IDLE_S``: it stopped reading) is
disconnected and its slot freed (``server.ws_idle``).

``seq`` counts the frames made for this client (dropped ones included), so a jump in ``seq``
is a frame lost to a slow connection; ``first_sample`` is the loop sequence number of the first
row, and with ``decimate = N`` the rows are the samples whose sequence number is a multiple
of N, so consecutive frames continue at ``first_sample + N·len(samples)`` unless something was
lost. Non-finite numbers are sent as ``null``.
"""

from __future__ import annotations

import asyncio
import collections
import json
import logging
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from starlette.websockets import WebSocket, WebSocketDisconnect, WebSocketState

from .ws_idle import DEFAULT_IDLE_S, ClientIdle, send_within

__all__ = ["StreamHub", "encode_frame_body"]

log = logging.getLogger("flexlab.stream")


def encode_frame_body(
    fields_json: str, rows: np.ndarray, first_sample: int, decimate: int
) -> str | None:
    """The frame without its leading ``{"seq": n`` (shared by every client), or None if empty."""
    if decimate > 1:
        seqs = np.arange(first_sample, first_sample + rows.shape[0])
        keep = seqs % decimate == 0
        if not keep.any():
            return None
        first = int(seqs[keep][0])
        rows = rows[keep]
    else:
        if rows.shape[0] == 0:
            return None
        first = first_sample
    if np.isfinite(rows).all():
        samples = json.dumps(rows.tolist())
    else:
        clean = [[v if np.isfinite(v) else None for v in r] for r in rows.tolist()]
        samples = json.dumps(clean)
    return (
        f', "first_sample": {first}, "decimate": {decimate}, '
        f'"fields": {fields_json}, "samples": {samples}}}'
    )


@dataclass(eq=False)
class _Client:
    decimate: int
    queue_frames: int
    queue: collections.deque[str] = field(default_factory=collections.deque)
    wake: asyncio.Event = field(default_factory=asyncio.Event)
    seq: int = 0
    sent: int = 0
    dropped: int = 0
    close: tuple[int, str] | None = None  # (code, reason) to close with, set by the hub


class StreamHub:
    """Fan-out of sample batches to websocket clients with bounded per-client queues."""

    def __init__(
        self,
        fields: Sequence[str],
        *,
        queue_frames: int = 16,
        max_clients: int = 200,
        idle_s: float = DEFAULT_IDLE_S,
    ) -> None:
        self._fields_json = json.dumps(list(fields))
        self.queue_frames = int(queue_frames)
        self.max_clients = int(max_clients)
        self.idle_s = float(idle_s)
        self.evicted = 0  # clients disconnected for not reading
        self._clients: set[_Client] = set()
        self._aio: asyncio.AbstractEventLoop | None = None
        self._lock = threading.Lock()
        self.frames_published = 0
        self.frames_dropped = 0
        #: (code, reason) while the loop is down: clients are closed with it, new ones too.
        self.down: tuple[int, str] | None = None

    # --- wiring --------------------------------------------------------------------------
    def bind(self, loop: asyncio.AbstractEventLoop) -> None:
        """The asyncio loop that serves the websockets (set in the app's lifespan)."""
        self._aio = loop

    @property
    def n_clients(self) -> int:
        return len(self._clients)

    def stats(self) -> dict[str, int]:
        """Counters for the state endpoint and the benchmark."""
        return {
            "clients": len(self._clients),
            "frames_published": self.frames_published,
            "frames_dropped": self.frames_dropped,
            "clients_evicted": self.evicted,
        }

    # --- producer side (any thread) ------------------------------------------------------
    def publish(self, rows: np.ndarray, first_sample: int) -> None:
        """Queue a batch of consecutive rows (called from the pump thread). Never blocks."""
        aio = self._aio
        if aio is None or not self._clients or rows.shape[0] == 0:
            return
        try:
            aio.call_soon_threadsafe(self._dispatch, rows, first_sample)
        except RuntimeError:  # the event loop is closing
            pass

    def _dispatch(self, rows: np.ndarray, first_sample: int) -> None:
        """Event-loop side: encode once per decimation factor, enqueue for every client."""
        bodies: dict[int, str | None] = {}
        self.frames_published += 1
        for client in list(self._clients):
            n = client.decimate
            if n not in bodies:
                bodies[n] = encode_frame_body(self._fields_json, rows, first_sample, n)
            body = bodies[n]
            if body is None:
                continue
            client.seq += 1
            if len(client.queue) >= client.queue_frames:
                client.queue.popleft()
                client.dropped += 1
                self.frames_dropped += 1
            client.queue.append(f'{{"seq": {client.seq}{body}')
            client.wake.set()

    def close_all_threadsafe(self, code: int, reason: str) -> None:
        """Close every client with ``code``/``reason`` and refuse new ones the same way,
        until :meth:`reopen` (any thread: the loop went down)."""
        self.down = (code, reason)
        aio = self._aio
        if aio is None:
            return
        try:
            aio.call_soon_threadsafe(self._close_clients, code, reason)
        except RuntimeError:  # the event loop is closing
            pass

    def reopen(self) -> None:
        """Accept clients again (the loop is back)."""
        self.down = None

    def _close_clients(self, code: int, reason: str) -> None:
        for client in list(self._clients):
            client.close = (code, reason)
            client.wake.set()

    # --- consumer side (event loop) ------------------------------------------------------
    async def serve(self, ws: WebSocket, decimate: int = 1) -> None:
        """Run one websocket client until it disconnects."""
        await ws.accept()
        # Accepted first: a close before the handshake is a bare HTTP 403 to the client.
        if len(self._clients) >= self.max_clients:
            await ws.close(code=1013, reason="too many clients")
            return
        if self.down is not None:
            await ws.close(code=self.down[0], reason=self.down[1])
            return
        client = _Client(decimate=max(1, int(decimate)), queue_frames=self.queue_frames)
        self._clients.add(client)
        sender = asyncio.create_task(self._send_loop(ws, client))
        receiver = asyncio.create_task(self._receive_loop(ws))
        try:
            await asyncio.wait({sender, receiver}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            self._clients.discard(client)
            for task in (sender, receiver):
                task.cancel()
            await asyncio.gather(sender, receiver, return_exceptions=True)
            if ws.application_state is WebSocketState.CONNECTED:
                try:
                    await asyncio.wait_for(ws.close(), self.idle_s)
                except Exception:  # noqa: BLE001 - the peer is already gone
                    pass

    async def _send_loop(self, ws: WebSocket, client: _Client) -> None:
        try:
            while True:
                await client.wake.wait()
                client.wake.clear()
                while client.queue:
                    await send_within(ws, client.queue.popleft(), self.idle_s)
                    client.sent += 1
                if client.close is not None:
                    await asyncio.wait_for(
                        ws.close(code=client.close[0], reason=client.close[1]), self.idle_s
                    )
                    return
        except ClientIdle:
            self.evicted += 1
        except (WebSocketDisconnect, RuntimeError, OSError, TimeoutError):
            return

    async def _receive_loop(self, ws: WebSocket) -> None:
        """Drain (and ignore) what the client sends; returns when it disconnects."""
        try:
            while True:
                message = await ws.receive()
                if message["type"] == "websocket.disconnect":
                    return
        except (WebSocketDisconnect, RuntimeError, OSError):
            return

    async def close_all(self) -> None:
        """Wake every sender so the websockets finish (at shutdown)."""
        for client in list(self._clients):
            client.wake.set()
