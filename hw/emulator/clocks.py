"""What drives the emulated board's clock: the wall clock, or the host's commands.

- ``realtime``: ``run_realtime`` ticks the board at its rate on the wall clock (select-paced,
  with a short spin before each tick: a VM wakes a sleeper up to ~1 ms late, which a 1 kHz
  board cannot afford) and reads host bytes between ticks.
- ``lockstep``: ``run_lockstep`` ticks once per received COMMAND (and once after a reply such as
  HELLO's), so the device clock follows the host and the link round trip is measured alone.
- ``virtual``: no thread; the caller ticks (``DeviceEmulator.tick``).

``TickSchedule`` is the realtime clock's origin and how well it kept time (late ticks, the
worst lateness and tick time, schedule jumps after a suspension).
"""

from __future__ import annotations

import os
import select
import time
from contextlib import AbstractContextManager
from dataclasses import dataclass
from typing import Any, Literal, Protocol

from .board import EmulatedBoard
from .link import PtyLink

__all__ = [
    "Clock",
    "ClockedDevice",
    "TickSchedule",
    "run_realtime",
    "run_lockstep",
    "claim_priority",
]

Clock = Literal["realtime", "virtual", "lockstep"]

_CATCH_UP_LIMIT_S = 0.2  # [s] further behind than this, the tick schedule jumps
_TICK_SPIN_S = 3e-4  # [s] the device thread polls (spins) this long before each tick


@dataclass
class TickSchedule:
    """The wall-clock origin of device time 0 and the realtime clock's timing record [s]."""

    t0: float = 0.0  # time.monotonic() of device time 0
    late_ticks: int = 0
    max_tick_lateness_s: float = 0.0
    max_tick_exec_s: float = 0.0
    schedule_jumps: int = 0

    def reset_stats(self) -> None:
        self.late_ticks = 0
        self.max_tick_lateness_s = 0.0
        self.max_tick_exec_s = 0.0
        self.schedule_jumps = 0

    def next_tick_s(self, now_us: int, period_us: int) -> float:
        """Wall time [s] of the tick after device time ``now_us``."""
        return self.t0 + (now_us + period_us) / 1e6


class ClockedDevice(Protocol):
    """What a clock drives (``DeviceEmulator``): its board, wire and schedule, the lock they
    share, a wake-up pipe, and the two steps a clock takes (read input, tick)."""

    board: EmulatedBoard
    wire: PtyLink
    schedule: TickSchedule
    rt_priority: int | None
    rt_effective: bool  # set by the clock: whether SCHED_FIFO took effect
    replied: bool  # set by read_input, cleared by the lockstep clock

    @property
    def lock(self) -> AbstractContextManager[Any]: ...
    @property
    def stopping(self) -> bool: ...
    @property
    def wake_fd(self) -> int: ...
    def read_input(self, t_us: int) -> bool: ...
    def tick_locked(self) -> None: ...


def claim_priority(rt_priority: int | None) -> bool:
    """SCHED_FIFO for the calling (device) thread when asked and allowed: it stands in for an
    MCU. Returns whether it took effect."""
    if rt_priority is None or not hasattr(os, "sched_setscheduler"):
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt_priority))
    except (OSError, ValueError):
        return False
    return True


def _drain(fd: int) -> None:
    try:
        while os.read(fd, 64):
            pass
    except (BlockingIOError, OSError):
        pass


def run_realtime(emu: ClockedDevice) -> None:
    """The device thread of the realtime clock, until ``emu`` is stopped."""
    emu.rt_effective = claim_priority(emu.rt_priority)
    board, link, sched = emu.board, emu.wire, emu.schedule
    while not emu.stopping:
        with emu.lock:
            now = time.monotonic()
            timeout = sched.next_tick_s(board.now_us, board.period_us) - now
            due = link.next_delayed_s()
            if due is not None:
                timeout = min(timeout, due - now)
            if link.tx_pending:
                timeout = min(timeout, 0.0005)
            master = link.master
            fds = [emu.wake_fd] + ([master] if master is not None else [])
        # Sleep until shortly before the tick, then poll.
        wait = timeout - _TICK_SPIN_S
        try:
            ready, _, _ = select.select(fds, [], [], wait if wait > 0 else 0.0)
        except (OSError, ValueError):
            ready = []
        if emu.wake_fd in ready:
            _drain(emu.wake_fd)
        with emu.lock:
            now = time.monotonic()
            _run_due_ticks(emu, now)
            if master is not None and master in ready and link.master == master:
                wall_us = int((now - sched.t0) * 1e6)
                # Input belongs to the period after the last tick, never beyond the next.
                t_us = min(max(board.now_us, wall_us), board.now_us + board.period_us - 1)
                emu.read_input(t_us)
            link.flush(now)


def _run_due_ticks(emu: ClockedDevice, now: float) -> None:
    board, sched = emu.board, emu.schedule
    behind = now - sched.next_tick_s(board.now_us, board.period_us)
    if behind > _CATCH_UP_LIMIT_S:
        # Suspended (debugger, overload): do not replay it, jump the schedule.
        sched.schedule_jumps += 1
        sched.t0 = now - (board.now_us + board.period_us) / 1e6
        behind = 0.0
    while behind >= 0:
        if behind > board.period_us / 1e6:
            sched.late_ticks += 1
        if behind > sched.max_tick_lateness_s:
            sched.max_tick_lateness_s = behind
        t_start = time.monotonic()
        emu.tick_locked()
        exec_s = time.monotonic() - t_start
        if exec_s > sched.max_tick_exec_s:
            sched.max_tick_exec_s = exec_s
        behind = now - sched.next_tick_s(board.now_us, board.period_us)


def run_lockstep(emu: ClockedDevice) -> None:
    """The device thread of the lockstep clock, until ``emu`` is stopped."""
    emu.rt_effective = claim_priority(emu.rt_priority)
    link = emu.wire
    while not emu.stopping:
        with emu.lock:
            master = link.master
            fds = [emu.wake_fd] + ([master] if master is not None else [])
        try:
            ready, _, _ = select.select(fds, [], [], 0.05)
        except (OSError, ValueError):
            ready = []
        if emu.wake_fd in ready:
            _drain(emu.wake_fd)
        if master is None or master not in ready:
            continue
        with emu.lock:
            if link.master != master:
                continue
            emu.replied = False
            commanded = emu.read_input(emu.board.now_us)
            if commanded or emu.replied:
                emu.tick_locked()
            link.flush(time.monotonic())
