"""``DeviceEmulator``: the emulated board (``board``) on its pty (``link``), driven by a clock
(``clocks``), with thread-safe fault switches and a status report for tests and the lecturer."""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path
from typing import Any

from controlcore.params import FlexLinkParams

from ..device import DeviceCore
from ..sim import ActuatorOptions, SimRig
from .board import EmulatedBoard
from .clocks import Clock, TickSchedule, run_lockstep, run_realtime
from .link import PtyLink

__all__ = ["DeviceEmulator"]


class DeviceEmulator:
    """An emulated DAQ board on a pty. See the package docstring."""

    def __init__(
        self,
        link: str | os.PathLike[str] | None = None,
        *,
        rate_hz: int = 1000,
        clock: Clock = "realtime",
        params: FlexLinkParams | None = None,
        n_modes: int = 5,
        actuator: ActuatorOptions | None = None,
        gauge_noise_v: float = 0.0,
        seed: int | None = 0,
        device_id: int = 0x454D55,
        rt_priority: int | None = None,
    ) -> None:
        if clock not in ("realtime", "virtual", "lockstep"):
            raise ValueError(f"clock must be realtime, virtual or lockstep, got {clock!r}")
        self.clock = clock
        self.rt_priority = rt_priority
        self.rt_effective = False  # True once the device thread runs SCHED_FIFO
        self.schedule = TickSchedule(time.monotonic())
        self.board = EmulatedBoard(
            self._device_now_us,
            rate_hz=rate_hz,
            params=params,
            n_modes=n_modes,
            actuator=actuator,
            gauge_noise_v=gauge_noise_v,
            seed=seed,
            device_id=device_id,
        )
        self.wire = PtyLink(link, seed=seed)
        self.lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._silent_since_us: int | None = None
        self.replied = False  # the last input drew a reply (lockstep ticks after HELLO too)
        self._reset_command_gaps()

    # --- what tests and the CLI read -----------------------------------------------------
    @property
    def core(self) -> DeviceCore:
        return self.board.core

    @property
    def rig(self) -> SimRig:
        return self.board.rig

    @property
    def link(self) -> Path | None:
        return self.wire.link

    @property
    def port(self) -> str:
        """The path a host opens: the link when one was asked for, else the pty slave."""
        return self.wire.port

    @property
    def pty_name(self) -> str:
        return self.wire.pty_name

    @property
    def plugged(self) -> bool:
        return self.wire.plugged

    @property
    def tx_corrupted(self) -> int:
        return self.wire.tx_corrupted

    @property
    def tx_muted(self) -> int:
        return self.wire.tx_muted

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    @property
    def wake_fd(self) -> int:
        """Readable when a switch changed: the device thread re-plans its wait."""
        return self._wake_r

    # --- lifecycle -----------------------------------------------------------------------
    def open(self) -> str:
        """Create the pty (and the link to it); returns ``port``."""
        with self.lock:
            return self.wire.open()

    def start(self) -> str:
        """Open the pty and, for the realtime and lockstep clocks, start the device thread."""
        port = self.open()
        if self.clock != "virtual" and self._thread is None:
            self._stop.clear()
            self.schedule.t0 = time.monotonic() - self.board.now_us / 1e6
            target = run_realtime if self.clock == "realtime" else run_lockstep
            self._thread = threading.Thread(
                target=target, args=(self,), name="flexlink-emulator", daemon=True
            )
            self._thread.start()
        return port

    def stop(self) -> None:
        """Stop the thread, close the pty and remove the link."""
        self._stop.set()
        self._wake()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        with self.lock:
            self.wire.close()
        for fd in (self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass
        self._wake_r = self._wake_w = -1

    def __enter__(self) -> DeviceEmulator:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _wake(self) -> None:
        try:
            os.write(self._wake_w, b"w")
        except OSError:
            pass

    # --- fault switches ------------------------------------------------------------------
    def set_silent(self, on: bool) -> None:
        """Stop answering (transmit nothing) while still obeying what is received."""
        with self.lock:
            self.wire.silent = bool(on)
            self._silent_since_us = self._device_now_us() if on else None

    def set_corrupt_every(self, n: int) -> None:
        """Flip one bit in every ``n``-th transmitted frame (0 disables)."""
        if n < 0:
            raise ValueError("corrupt_every must be >= 0")
        with self.lock:
            self.wire.corrupt_every = int(n)

    def set_latency(self, seconds: float) -> None:
        """Hold every transmitted frame this long [s] before it reaches the wire."""
        if not 0 <= seconds <= 5:
            raise ValueError("latency must be within [0, 5] s")
        with self.lock:
            self.wire.latency_s = float(seconds)

    def set_estop(self, on: bool) -> None:
        with self.lock:
            self.board.estop = bool(on)

    def unplug(self) -> None:
        """Pull the cable: close the pty, remove the link; the board loses power."""
        with self.lock:
            self.wire.close()
            self.board.core.power_up()
            self.board.note_output()
        self._wake()

    def replug(self) -> str:
        """Plug back in: a new pty behind the same link; the board boots fresh."""
        with self.lock:
            self.board.core.power_up()
            port = self.wire.open()
        self._wake()
        return port

    def reset(self) -> None:
        """Clear every switch, put the arm back at rest, reboot the board (if plugged)."""
        with self.lock:
            self.wire.clear_switches()
            self._silent_since_us = None
            self.wire.reset_counters()
            self.schedule.reset_stats()
            self._reset_command_gaps()
            self.board.reset()
            if not self.wire.plugged:
                self.wire.open()
        self._wake()

    def _reset_command_gaps(self) -> None:
        self.max_command_gap_s = 0.0  # [s] longest wait between valid COMMANDs (wall clock)
        self._last_command_wall: float | None = None

    def status(self) -> dict[str, Any]:
        """The device's own view, for tests and the lecturer (JSON-serialisable)."""
        with self.lock:
            c, b, w, s = self.board.core, self.board, self.wire, self.schedule
            d = c.decoder
            return {
                "t_us": self._device_now_us(),
                "port": self.port,
                "pty": self.pty_name,
                "plugged": self.plugged,
                "clock": self.clock,
                "rate_hz": c.rate_hz,
                "streaming": c.streaming,
                "enabled": c.enabled,
                "status": int(c.status),
                "fault_code": int(c.fault_code),
                "output_torque_nm": c.output_torque_nm,
                "last_output_change_us": b.last_output_change_us,
                "last_command_us": c.last_cmd_us,
                # time.monotonic() of device time 0 (realtime clock; same clock in every
                # process on this machine), so a test can place device events on its own clock
                "clock_origin_s": s.t0,
                "cmd_seq": c.cmd_seq,
                "silent": w.silent,
                "silent_since_us": self._silent_since_us,
                "corrupt_every": w.corrupt_every,
                "latency_s": w.latency_s,
                "estop": b.estop,
                "ticks": b.ticks,
                "tx_frames": w.tx_frames,
                "tx_corrupted": w.tx_corrupted,
                "tx_muted": w.tx_muted,
                "tx_dropped": w.tx_dropped,
                "rx_bytes": w.rx_bytes,
                "rx_frames": d.frames,
                "rx_crc_errors": d.crc_errors,
                "rx_framing_errors": d.framing_errors,
                "rx_lost": c.rx_lost,
                "watchdog_trips": c.watchdog_trips,
                "late_ticks": s.late_ticks,
                "max_tick_lateness_s": s.max_tick_lateness_s,
                "max_tick_exec_s": s.max_tick_exec_s,
                "max_command_gap_s": self.max_command_gap_s,
                "schedule_jumps": s.schedule_jumps,
                "rt_priority": self.rt_effective,
                "hub_angle_rad": float(self.board.rig.true_state[0]),
            }

    # --- the device's work (lock held) -----------------------------------------------------
    def _device_now_us(self) -> int:
        if self.clock == "realtime" and self._thread is not None:
            return max(self.board.now_us, int((time.monotonic() - self.schedule.t0) * 1e6))
        return self.board.now_us

    def read_input(self, t_us: int) -> bool:
        """Read what the host sent and run it through the board; True if a COMMAND arrived."""
        data = self.wire.read()
        if not data:
            return False
        core = self.board.core
        before_seq = core.cmd_seq
        out = self.board.receive(data, t_us)
        if out:
            self.wire.transmit(out, time.monotonic())
        self.replied = bool(out)
        if core.cmd_seq == before_seq:
            return False
        wall = time.monotonic()
        if self._last_command_wall is not None:
            gap = wall - self._last_command_wall
            if gap > self.max_command_gap_s and core.enabled:
                self.max_command_gap_s = gap
        self._last_command_wall = wall
        return True

    def tick_locked(self) -> None:
        """One board period; its SAMPLE goes out if the cable is in."""
        out = self.board.tick()
        if out and self.wire.plugged:
            self.wire.transmit(out, time.monotonic())

    # --- the virtual clock -----------------------------------------------------------------
    def poll(self) -> None:
        """Virtual clock: process what the host sent, at the current device time."""
        with self.lock:
            self.read_input(self.board.now_us)
            self.wire.flush(time.monotonic())

    def tick(self) -> None:
        """Virtual clock: process input, then advance one period and sample."""
        with self.lock:
            self.read_input(self.board.now_us)
            self.tick_locked()
            self.wire.flush(time.monotonic())
