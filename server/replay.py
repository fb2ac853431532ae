"""Replay of recorded runs: the row of a run at a replay time, replay clocks, and the driver
that shows them in the 3D view.

A run is read through its binary column sidecar (``server.run_data.column_store``, a memory
map), so finding the row at time t is a binary search on ``t`` and reading one row touches a
few pages, whatever the run's length: a 600 s run at 1 kHz is never loaded.

The replay time ``t_s`` is seconds from the run's first row (the same axis as the envelope
endpoint and the console's charts). The row shown at ``t_s`` is the last one recorded at or
before it (the state of the rig as of that time).

``ReplayClock``: a run, a time, playing or not, a speed; ``t_at(now)`` advances it while it
plays and stops it at the run's end. ``ReplayService`` holds the lecturer's show-to-everyone
clock and one clock per viewer replaying in its own 3D view (by view tag; kept
``VIEW_GRACE_S`` past its last change while that view is not connected), and runs a small
driver thread, only while a clock exists, that draws each clock's row ``rate_hz`` times a
second (only when it changed).
"""

from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from .run_data import RunData, column_store, open_run, run_dir
from .viz.scene import LIVE

__all__ = ["ReplayClock", "ReplayService", "RunFrames", "SPEED_MIN", "SPEED_MAX"]

FloatArray = npt.NDArray[np.float64]

#: Replay speeds allowed [-] (the console offers 0.25×, 1× and 4×).
SPEED_MIN = 0.05
SPEED_MAX = 16.0
#: Runs whose memory maps are kept open.
_CACHED_RUNS = 8
#: Clocks of viewers (besides the shared one), at most: one per relay client.
MAX_VIEW_CLOCKS = 256
#: [s] a viewer's clock outlives its 3D view's connection by this much since it was last set.
VIEW_GRACE_S = 30.0
#: A time this close to a row's counts as that row's (the CSV's t has ~1e-12 s rounding).
_T_EPS = 1e-9


class SceneLike(Protocol):
    def show_shared(self, sample: Any) -> None: ...
    def show_view(self, tag: str, sample: Any) -> bool: ...
    def view_tags(self) -> set[str]: ...


@dataclass
class RunFrames:
    """One run's rows by replay time: its columns through the memory-mapped sidecar."""

    run: RunData
    store: Any  # (n_columns, n_rows) memory map
    t: FloatArray  # [s] from the first row
    names: list[str]  # the columns the scene needs, in the store's order
    index: list[int]

    @classmethod
    def open(cls, path: Path) -> RunFrames:
        run = open_run(path)
        store = column_store(run)
        t_all = np.asarray(store[run.col("t")], dtype=np.float64)
        t = t_all - (t_all[0] if t_all.size else 0.0)
        wanted = [
            n
            for n in run.fields
            if n in ("t", "hub_angle", "reference", "tip_deflection", "tip_angle")
            or n.startswith(("q_", "strain_"))
        ]
        return cls(run, store, t, wanted, [run.col(n) for n in wanted])

    @property
    def duration_s(self) -> float:
        return float(self.t[-1]) if self.t.size else 0.0

    @property
    def n_rows(self) -> int:
        return int(self.t.size)

    def row_index(self, t_s: float) -> int:
        """The last row at or before ``t_s`` (the first row before the run's start)."""
        k = int(np.searchsorted(self.t, t_s + _T_EPS, side="right")) - 1
        return min(max(k, 0), max(self.n_rows - 1, 0))

    def sample_at(self, t_s: float) -> dict[str, float]:
        """The scene's inputs at ``t_s``: name → value, ``t`` as the replay time [s]."""
        if not self.n_rows:
            return {"t": 0.0}
        k = self.row_index(t_s)
        out = {n: float(self.store[j, k]) for n, j in zip(self.names, self.index, strict=True)}
        out["t"] = float(self.t[k])
        return out

    def events(self) -> list[dict[str, Any]]:
        """The run's events to step to: gain changes, controller switches, faults and mode
        transitions, each with ``t_s`` and a short ``label``."""
        t = np.asarray(self.store[self.run.col("t")], dtype=np.float64)
        out = []
        for ev in self.run.events_timeline(t):
            if ev.get("t_s") is None:
                continue
            out.append({"t_s": float(ev["t_s"]), "kind": str(ev["kind"]), "label": _label(ev)})
        return out


def _label(ev: dict[str, Any]) -> str:
    kind = ev.get("kind")
    if kind == "gains":
        changed = ev.get("changed") or ev.get("gains") or {}
        parts = [f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in changed.items()]
        return "gains " + " ".join(parts)
    if kind == "controller":
        return f"controller → {ev.get('name', '?')}"
    if kind == "transition":
        text = f"{ev.get('from', '?')} → {ev.get('to', '?')}"
        return f"{text} ({ev['reason']})" if ev.get("reason") else text
    detail = ev.get("reason") or ev.get("message") or ev.get("name") or ""
    return f"{kind} {detail}".strip()


@dataclass(frozen=True)
class ReplayClock:
    """A replay's state: ``t_s`` [s] of run ``run_id`` held at monotonic time ``mono`` (wall
    time ``since``), advancing at ``speed`` while ``playing``, stopping at ``duration_s``."""

    run_id: int
    duration_s: float
    t_s: float = 0.0
    playing: bool = False
    speed: float = 1.0
    mono: float = field(default_factory=time.monotonic)
    since: float = field(default_factory=time.time)
    session: int = 0

    def t_at(self, mono: float | None = None) -> float:
        if not self.playing:
            return self.t_s
        now = time.monotonic() if mono is None else mono
        return min(self.duration_s, self.t_s + max(0.0, now - self.mono) * self.speed)

    def ended(self, mono: float | None = None) -> bool:
        return self.playing and self.t_at(mono) >= self.duration_s

    def updated(
        self, *, t_s: float | None = None, playing: bool | None = None, speed: float | None = None
    ) -> ReplayClock:
        """The clock re-anchored now, with the values given changed."""
        now_mono, now_wall = time.monotonic(), time.time()
        t = self.t_at(now_mono) if t_s is None else min(max(t_s, 0.0), self.duration_s)
        play = self.playing if playing is None else playing
        if play and t >= self.duration_s and playing:  # play at the end: from the start
            t = 0.0
        return replace(
            self,
            t_s=t,
            playing=play,
            speed=self.speed if speed is None else speed,
            mono=now_mono,
            since=now_wall,
        )

    def to_json(self) -> dict[str, Any]:
        now = time.monotonic()
        return {
            "active": True,
            "run_id": self.run_id,
            "t_s": self.t_s,
            "since": self.since,
            "t_now_s": self.t_at(now),
            "playing": self.playing and not self.ended(now),
            "speed": self.speed,
            "duration_s": self.duration_s,
            "session": self.session,
            "server_time": time.time(),
        }


class ReplayService:
    """The lecturer's shared replay, the viewers' own 3D replays, and their driver thread."""

    def __init__(self, data_dir: Path, scene: SceneLike | None, *, rate_hz: float = 30.0):
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.data_dir = Path(data_dir)
        self.scene = scene
        self.period_s = 1.0 / rate_hz
        self._lock = threading.Lock()
        self._runs: OrderedDict[int, RunFrames] = OrderedDict()
        self._shared: ReplayClock | None = None
        self._views: dict[str, ReplayClock] = {}
        self._drawn: dict[str | None, tuple[int, int]] = {}  # (run, row) last drawn per clock
        self._sessions = 0
        self._thread: threading.Thread | None = None
        self._wake = threading.Event()
        self._draw_lock = threading.Lock()

    # --- runs ------------------------------------------------------------------------------
    def frames(self, run_id: int) -> RunFrames:
        """The run's frames (RunNotFound when there is no such finished run)."""
        with self._lock:
            frames = self._runs.get(run_id)
            if frames is not None:
                self._runs.move_to_end(run_id)
                return frames
        frames = RunFrames.open(run_dir(self.data_dir, run_id))
        with self._lock:
            self._runs[run_id] = frames
            while len(self._runs) > _CACHED_RUNS:
                self._runs.popitem(last=False)
        return frames

    # --- the shared replay -----------------------------------------------------------------
    @property
    def shared(self) -> ReplayClock | None:
        with self._lock:
            return self._shared

    def start_shared(
        self, run_id: int, *, t_s: float = 0.0, playing: bool = True, speed: float = 1.0
    ) -> ReplayClock:
        frames = self.frames(run_id)
        with self._lock:
            self._sessions += 1
            clock = ReplayClock(run_id, frames.duration_s, session=self._sessions, speed=speed)
            self._shared = clock.updated(t_s=t_s, playing=playing)
            self._drawn.pop(None, None)
            out = self._shared
        self._kick()
        return out

    def update_shared(self, **changes: Any) -> ReplayClock | None:
        with self._lock:
            if self._shared is None:
                return None
            self._shared = self._shared.updated(**changes)
            self._drawn.pop(None, None)
            out = self._shared
        self._kick()
        return out

    def end_shared(self) -> bool:
        with self._lock:
            had = self._shared is not None
            self._shared = None
            self._drawn.pop(None, None)
        if had and self.scene is not None:
            self.scene.show_shared(None)
        return had

    # --- one viewer's own 3D replay --------------------------------------------------------
    def view(self, tag: str) -> ReplayClock | None:
        with self._lock:
            return self._views.get(tag)

    def set_view(
        self, tag: str, run_id: int, *, t_s: float, playing: bool, speed: float
    ) -> ReplayClock:
        frames = self.frames(run_id)
        with self._lock:
            if tag not in self._views and len(self._views) >= MAX_VIEW_CLOCKS:
                raise OverflowError(f"{MAX_VIEW_CLOCKS} viewers replay already")
            clock = ReplayClock(run_id, frames.duration_s, speed=speed)
            self._views[tag] = clock.updated(t_s=t_s, playing=playing)
            self._drawn.pop(tag, None)
            out = self._views[tag]
        self._kick()
        return out

    def view_live(self, tag: str) -> None:
        """This viewer sees the live rig, even while the lecturer shows a replay."""
        self._end_view(tag, LIVE)

    def clear_view(self, tag: str) -> None:
        """This viewer follows the shared scene again (live, or the lecturer's replay)."""
        self._end_view(tag, None)

    def _end_view(self, tag: str, show: Any) -> None:
        """Drop this viewer's own replay; its 3D view then shows ``show`` (LIVE or None)."""
        with self._lock:
            self._views.pop(tag, None)
            self._drawn.pop(tag, None)
        if self.scene is not None:
            self.scene.show_view(tag, show)

    # --- drawing ---------------------------------------------------------------------------
    def draw_now(self) -> None:
        """Draw every clock's current row (the driver does this ``rate_hz`` times a second)."""
        if self.scene is None:
            return
        with self._draw_lock:  # the driver and a request's _kick: one draws at a time
            self._draw_clocks(self.scene)

    def _draw_clocks(self, scene: SceneLike) -> None:
        now, wall = time.monotonic(), time.time()
        with self._lock:
            clocks: list[tuple[str | None, ReplayClock]] = list(self._views.items())
            if self._shared is not None:
                clocks.append((None, self._shared))
        tags = scene.view_tags() if self._views else set()
        for key, clock in clocks:
            if key is not None and key not in tags:
                # Its 3D view is not connected (yet, or any more): keep the clock a while (the
                # iframe connects after the page asked, and reconnects when shown again).
                with self._lock:
                    self._drawn.pop(key, None)
                    if wall - clock.since > VIEW_GRACE_S and self._views.get(key) is clock:
                        del self._views[key]
                continue
            try:
                frames = self.frames(clock.run_id)
            except Exception:  # noqa: BLE001 - a run deleted under a replay: stop it
                with self._lock:
                    if key is None and self._shared is clock:
                        self._shared = None
                    elif key is not None:
                        self._views.pop(key, None)
                continue
            k = frames.row_index(clock.t_at(now))
            if self._drawn.get(key) == (clock.run_id, k):
                continue
            sample = frames.sample_at(float(frames.t[k]) if frames.n_rows else 0.0)
            if key is None:
                scene.show_shared(sample)
            elif not scene.show_view(key, sample):  # it left just now
                continue
            self._drawn[key] = (clock.run_id, k)

    def _busy(self) -> bool:
        with self._lock:
            return self._shared is not None or bool(self._views)

    def _kick(self) -> None:
        """Draw now, and run the driver while any clock exists."""
        self.draw_now()
        with self._lock:
            if self._thread is not None and self._thread.is_alive():
                self._wake.set()
                return
            self._thread = threading.Thread(target=self._drive, name="flexlab-replay", daemon=True)
            self._thread.start()

    def _drive(self) -> None:
        while True:
            self._wake.wait(self.period_s)
            self._wake.clear()
            with self._lock:
                if self._shared is None and not self._views:
                    self._thread = None
                    return
            try:
                self.draw_now()
            except Exception:  # noqa: BLE001 - the 3D view is optional; keep the clocks
                time.sleep(self.period_s)
