"""The pump room: ring → stream, 3D scene and recording, ``stream_hz`` times a second.

Owns the ``flexlab-pump`` thread and its cursor into the loop's ring. Each tick it copies the
rows the loop published since the last tick (never blocking the loop), hands them to the
stream hub, the newest to the 3D scene (at ``scene_hz``) and the run's rows to the recording.
It is also where the server notices the loop died: the stream clients are closed with a reason
(1011) and the run being recorded is closed as ``faulted``. A restarted loop process has a new
ring: the cursor starts again at its beginning.

May import: server.stream, server.recording, server.status.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from .recording import Recording
from .status import Status
from .stream import StreamHub

__all__ = ["Pump", "FINAL_LAG"]

log = logging.getLogger("flexlab.pump")

#: Rows behind the ring's write position that are not final yet: none, every published row
#: is final (controlcore.loop times a cycle before publishing it).
FINAL_LAG = 0


class Pump:
    """The thread moving samples from the loop to their readers."""

    def __init__(
        self,
        status: Status,
        stream: StreamHub,
        recording: Recording,
        *,
        stream_hz: float,
        scene_hz: float,
        show: Callable[[np.ndarray], None] | None = None,
    ) -> None:
        self.status = status
        self.stream = stream
        self.recording = recording
        self.period_s = 1.0 / stream_hz
        self.scene_period_s = 1.0 / scene_hz
        self.show = show
        #: More readers of each batch (rows, first sample seq): the bus. Each must return
        #: at once (queue and wake, never wait) and never raise.
        self.taps: list[Callable[[np.ndarray, int], None]] = []
        self.lost_rows = 0
        self._ring: Any = None
        self._seq = 0
        self._last_scene = 0.0
        self._was_alive = True
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._watcher: threading.Thread | None = None
        self._tick_lock = threading.Lock()

    @property
    def loop(self) -> Any:
        return self.status.loop

    def start(self) -> None:
        self._ring = self.loop.ring
        self._seq = self._ring.seq
        self._stop.clear()
        self._thread = threading.Thread(target=self._main, name="flexlab-pump", daemon=True)
        self._thread.start()
        self._watcher = threading.Thread(target=self._watch, name="flexlab-watch", daemon=True)
        self._watcher.start()

    def stop(self) -> None:
        self._stop.set()
        for thread in (self._thread, self._watcher):
            if thread is not None:
                thread.join(timeout=2.0)

    def _watch(self) -> None:
        """Tick the moment the loop ends (``LoopHandle.wait_until_ended``), not at the next
        pump tick: the FAULT row, the stream's close and the run's record follow at once."""
        while not self._stop.is_set():
            if not self.status.alive:
                self._stop.wait(0.05)  # down until Reset
                continue
            if self.loop.wait_until_ended(0.5):
                try:
                    self.tick()
                except Exception:  # noqa: BLE001 - the watcher must never die
                    log.exception("pump tick after the loop's death failed")

    def _main(self) -> None:
        deadline = time.monotonic()
        failing = False
        while not self._stop.is_set():
            deadline += self.period_s
            delay = deadline - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                deadline = time.monotonic()
            try:
                self.tick()
                failing = False
            except Exception:  # noqa: BLE001 - the pump must never die
                if not failing:  # logged once per failure streak, not every tick
                    log.exception("pump tick failed")
                failing = True

    def final_seq(self) -> int:
        """Rows below this sequence number are final."""
        return self.loop.ring.seq - FINAL_LAG

    def tick(self) -> None:
        """One pump tick: notice a dead or restarted loop, stream, show, record."""
        with self._tick_lock:
            alive = self.status.alive
            if not alive and not self._was_alive:
                return
            if alive and not self._was_alive:
                self.stream.reopen()
            if not alive:
                # Asking the dead loop's status makes it publish its last row (FAULT, torque
                # 0): streamed and recorded below like any other, then the clients are told.
                self.status.get(fresh=True)
            ring = self.loop.ring
            if ring is not self._ring or ring.seq < self._seq:
                self._ring = ring  # a new loop process: its ring starts again at 0
                self._seq = 0
            final = ring.seq - FINAL_LAG
            if final > self._seq:
                rows, nxt = ring.read_since(self._seq, max_rows=final - self._seq)
                first = nxt - rows.shape[0]
                if first > self._seq:
                    self.lost_rows += first - self._seq
                self._seq = nxt
                if rows.shape[0]:
                    self.stream.publish(rows, first)
                    for tap in self.taps:
                        tap(rows, first)
                    self._show(rows[-1])
            if not alive:  # the clients first (the FAULT row is on its way), then the run
                reason = self.status.get()["reason"]
                log.error("the control loop is down: %s", reason)
                self.stream.close_all_threadsafe(1011, f"control loop down: {reason}"[:120])
            if self.recording.recorder.active_id is not None:
                with self.recording.lock:
                    self.recording.step(ring, final)
            if not alive:
                self._close_run(reason)
            self._was_alive = alive

    def drain(self, timeout_s: float = 0.2) -> None:
        """Wait (bounded) for the loop's next rows, then record them (recording lock held)."""
        if not self.status.alive:
            return
        want = self.loop.ring.seq + 1 + FINAL_LAG
        deadline = time.monotonic() + timeout_s
        # Bounded poll of shared memory: the next rows are at most a few periods away.
        while self.loop.ring.seq < want and time.monotonic() < deadline:
            time.sleep(0.001)
        self.recording.step(self.loop.ring, self.final_seq())

    def _close_run(self, reason: str) -> None:
        with self.recording.lock:  # a run the FAULT row did not end (rows lost meanwhile)
            if self.recording.recorder.active_id is not None:
                self.recording.close(None, reason, faulted=True)

    def _show(self, row: np.ndarray) -> None:
        if self.show is None:
            return
        now = time.monotonic()
        if now - self._last_scene < self.scene_period_s:
            return
        self._last_scene = now
        try:
            self.show(row)
        except Exception:  # noqa: BLE001 - the view is optional; never stop the pump
            log.exception("3D scene update failed; the scene is switched off")
            self.show = None
