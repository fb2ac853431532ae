"""A FlexLink DAQ emulator on a pseudo-terminal: the device protocol with a SimRig behind it.

The emulator opens a pty pair (``os.openpty``), optionally symlinks a stable path to the slave
side (``--link /tmp/flexlink0``) and runs the protocol state machine ``hw.device.DeviceCore``
against a simulated rig. The serial backend opens the slave like any USB serial port, so the
real driver path (pyserial, framing, CRC, watchdog) is exercised without hardware.

Clocks:
- ``realtime``: a thread ticks the device at its rate on the wall clock (select-paced); each
  tick steps the plant one period with the time-weighted average of the torque the device
  applied during that period, samples the sensors, runs the watchdog and streams a SAMPLE.
- ``virtual``: no thread; the caller calls ``tick()`` (and ``poll()``) — deterministic tests.
- ``lockstep``: a thread ticks once per received COMMAND (and once after HELLO): the device
  clock follows the host, which measures the pure link round trip.

Fault switches (methods, CLI flags and control commands on stdin):
``silence on|off`` (stop answering: nothing transmitted, input still obeyed),
``corrupt N`` (flip one bit in every Nth transmitted frame, 0 = off),
``latency S`` (hold every transmitted frame S seconds), ``unplug`` / ``replug`` (close the
pty and remove the link, as a USB cable pull; the board loses power and resets) and
``estop on|off``. ``status`` answers a JSON line with the device's view (output torque,
counters, switches); ``reset`` clears the switches and puts the arm back at rest.

``main(argv)`` is the CLI behind ``flexlab emulator``: it prints the port path on the first
stdout line, then one JSON line per control command read from stdin.
"""

from __future__ import annotations

import argparse
import collections
import gc
import json
import os
import queue
import select
import signal
import subprocess
import sys
import threading
import time
import tty
from pathlib import Path
from typing import Any, Literal, TextIO

import numpy as np

from controlcore.params import FlexLinkParams
from controlcore.signals import DeviceStatus

from .device import DeviceConfig, DeviceCore, InputFlag
from .protocol import CRC_LEN, HEADER_LEN, CapsFlag
from .sim import ActuatorOptions, SimRig

__all__ = [
    "DeviceEmulator",
    "EmulatorProcess",
    "EMULATOR_RATES_HZ",
    "run_emulator",
    "main",
]

Clock = Literal["realtime", "virtual", "lockstep"]

#: Rates the emulated board accepts in HELLO [Hz] (each divides 1 MHz).
EMULATOR_RATES_HZ = (250, 500, 1000, 2000, 4000, 5000, 8000, 10000)
_TX_CAP = 8192  # [bytes] emulated UART transmit buffer; frames beyond it are dropped
_CATCH_UP_LIMIT_S = 0.2  # [s] further behind than this, the tick schedule jumps
_TICK_SPIN_S = 3e-4  # [s] the device thread polls (spins) this long before each tick


class DeviceEmulator:
    """An emulated DAQ board on a pty. Thread-safe fault switches; see the module docstring."""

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
        if rate_hz not in EMULATOR_RATES_HZ:
            raise ValueError(f"rate_hz must be one of {EMULATOR_RATES_HZ}, got {rate_hz}")
        self.link = Path(link) if link is not None else None
        self.clock = clock
        self.rt_priority = rt_priority
        self.rt_effective = False  # True once the device thread runs SCHED_FIFO
        self.rig = SimRig(
            params,
            n_modes,
            dt=1.0 / rate_hz,
            clock="virtual",
            actuator=actuator,
            gauge_noise_v=gauge_noise_v,
            seed=seed,
        )
        p = self.rig.params
        # 16-bit codes: the rig's ADC LSB when it has <= 16 bits, else a coarser 16-bit scale.
        self.volts_per_code = (
            self.rig.gauges.lsb if p.adc_bits <= 16 else 2.0 * p.adc_range / 65536.0
        )
        self.config = DeviceConfig(
            gauge_positions_m=tuple(p.gauge_positions),
            gauge_volts_per_strain=(p.strain_to_volts,) * len(p.gauge_positions),
            gauge_volts_per_code=self.volts_per_code,
            encoder_counts_per_rev=p.encoder_counts_per_rev,
            torque_limit_nm=p.torque_limit,
            rates_hz=EMULATOR_RATES_HZ,
            default_rate_hz=rate_hz,
            device_id=device_id,
            name="flexlink-emulator v1",
            flags=int(CapsFlag.EMULATED),
        )
        self.core = DeviceCore(self.config)
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._master: int | None = None
        self._slave: int | None = None
        self.pty_name = ""
        # switches
        self.silent = False
        self.corrupt_every = 0
        self.latency_s = 0.0
        self._estop = False
        self._rng = np.random.default_rng(seed)
        self._silent_since_us: int | None = None
        self._replied = False
        self._reset_clock()
        self._reset_counters()
        self._restart_rig()

    # --- setup ---------------------------------------------------------------------------
    def _reset_clock(self) -> None:
        self._t0 = time.monotonic()  # wall time of device time 0
        self._now_us = 0  # device time of the last tick [µs] (not wrapped)
        self._period_us = self.core.period_us
        self._seg_start_us = 0  # start of the current torque-integration segment
        self._tau_integral = 0.0  # [N m µs] over the current period
        self._ticks = 0

    def _reset_counters(self) -> None:
        self.tx_frames = 0
        self.tx_corrupted = 0
        self.tx_muted = 0
        self.tx_dropped = 0
        self.rx_bytes = 0
        self.late_ticks = 0
        self.max_tick_lateness_s = 0.0
        self.max_tick_exec_s = 0.0
        self.max_command_gap_s = 0.0  # [s] longest wait between valid COMMANDs (wall clock)
        self._last_command_wall: float | None = None
        self.schedule_jumps = 0
        self.last_output_change_us = 0
        self._txbuf = bytearray()
        self._delayed: collections.deque[tuple[float, bytes]] = collections.deque()

    def _restart_rig(self) -> None:
        self.rig.close()
        self.rig.configure()
        self.rig.activate()

    @property
    def port(self) -> str:
        """The path a host opens: the link when one was asked for, else the pty slave."""
        return str(self.link) if self.link is not None else self.pty_name

    @property
    def plugged(self) -> bool:
        return self._master is not None

    def open(self) -> str:
        """Create the pty (and the link to it); returns ``port``."""
        with self._lock:
            if self._master is not None:
                return self.port
            master, slave = os.openpty()
            tty.setraw(slave)  # no echo, no line editing, before any host opens it
            os.set_blocking(master, False)
            self._master, self._slave = master, slave
            self.pty_name = os.ttyname(slave)
            if self.link is not None:
                self.link.parent.mkdir(parents=True, exist_ok=True)
                tmp = self.link.with_name(self.link.name + ".tmp")
                if tmp.is_symlink() or tmp.exists():
                    tmp.unlink()
                os.symlink(self.pty_name, tmp)
                os.replace(tmp, self.link)
            return self.port

    def start(self) -> str:
        """Open the pty and, for the realtime and lockstep clocks, start the device thread."""
        port = self.open()
        if self.clock != "virtual" and self._thread is None:
            self._stop.clear()
            self._t0 = time.monotonic() - self._now_us / 1e6
            target = self._run_realtime if self.clock == "realtime" else self._run_lockstep
            self._thread = threading.Thread(target=target, name="flexlink-emulator", daemon=True)
            self._thread.start()
        return port

    def stop(self) -> None:
        """Stop the thread, close the pty and remove the link."""
        self._stop.set()
        self._wake()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        with self._lock:
            self._close_pty()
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

    def _close_pty(self) -> None:
        for fd in (self._master, self._slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = None
        self._txbuf.clear()
        self._delayed.clear()
        if self.link is not None and self.link.is_symlink():
            try:
                self.link.unlink()
            except FileNotFoundError:
                pass

    def _wake(self) -> None:
        try:
            os.write(self._wake_w, b"w")
        except OSError:
            pass

    # --- fault switches ------------------------------------------------------------------
    def set_silent(self, on: bool) -> None:
        """Stop answering (transmit nothing) while still obeying what is received."""
        with self._lock:
            self.silent = bool(on)
            self._silent_since_us = self._device_now_us() if on else None

    def set_corrupt_every(self, n: int) -> None:
        """Flip one bit in every ``n``-th transmitted frame (0 disables)."""
        if n < 0:
            raise ValueError("corrupt_every must be >= 0")
        with self._lock:
            self.corrupt_every = int(n)

    def set_latency(self, seconds: float) -> None:
        """Hold every transmitted frame this long [s] before it reaches the wire."""
        if not 0 <= seconds <= 5:
            raise ValueError("latency must be within [0, 5] s")
        with self._lock:
            self.latency_s = float(seconds)

    def set_estop(self, on: bool) -> None:
        with self._lock:
            self._estop = bool(on)

    def unplug(self) -> None:
        """Pull the cable: close the pty, remove the link; the board loses power."""
        with self._lock:
            self._close_pty()
            self.core.power_up()
            self._note_output()
        self._wake()

    def replug(self) -> str:
        """Plug back in: a new pty behind the same link; the board boots fresh."""
        with self._lock:
            self.core.power_up()
            port = self.open()
        self._wake()
        return port

    def reset(self) -> None:
        """Clear every switch, put the arm back at rest, reboot the board (if plugged)."""
        with self._lock:
            self.silent = False
            self._silent_since_us = None
            self.corrupt_every = 0
            self.latency_s = 0.0
            self._estop = False
            self.core.power_up()
            self._txbuf.clear()
            self._delayed.clear()
            self._restart_rig()
            if self.rig.dt != 1.0 / self.core.rate_hz:
                self.rig.retime(1.0 / self.core.rate_hz)
            self._period_us = self.core.period_us
            self._reset_counters()
            self._note_output()
            if self._master is None:
                self.open()
        self._wake()

    def status(self) -> dict[str, Any]:
        """The device's own view, for tests and the lecturer (JSON-serialisable)."""
        with self._lock:
            c = self.core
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
                "last_output_change_us": self.last_output_change_us,
                "last_command_us": c.last_cmd_us,
                # time.monotonic() of device time 0 (realtime clock; same clock in every
                # process on this machine), so a test can place device events on its own clock
                "clock_origin_s": self._t0,
                "cmd_seq": c.cmd_seq,
                "silent": self.silent,
                "silent_since_us": self._silent_since_us,
                "corrupt_every": self.corrupt_every,
                "latency_s": self.latency_s,
                "estop": self._estop,
                "ticks": self._ticks,
                "tx_frames": self.tx_frames,
                "tx_corrupted": self.tx_corrupted,
                "tx_muted": self.tx_muted,
                "tx_dropped": self.tx_dropped,
                "rx_bytes": self.rx_bytes,
                "rx_frames": d.frames,
                "rx_crc_errors": d.crc_errors,
                "rx_framing_errors": d.framing_errors,
                "rx_lost": c.rx_lost,
                "watchdog_trips": c.watchdog_trips,
                "late_ticks": self.late_ticks,
                "max_tick_lateness_s": self.max_tick_lateness_s,
                "max_tick_exec_s": self.max_tick_exec_s,
                "max_command_gap_s": self.max_command_gap_s,
                "schedule_jumps": self.schedule_jumps,
                "rt_priority": self.rt_effective,
                "hub_angle_rad": float(self.rig.true_state[0]),
            }

    def handle_command(self, line: str) -> dict[str, Any]:
        """One control line (``status``, ``silence on``, ``corrupt 10``, …) → a JSON reply."""
        words = line.split()
        if not words:
            return {"ok": False, "error": "empty command"}
        cmd, args = words[0].lower(), words[1:]
        try:
            if cmd == "status":
                return {"ok": True, **self.status()}
            if cmd in ("silence", "estop"):
                on = _on_off(args)
                (self.set_silent if cmd == "silence" else self.set_estop)(on)
            elif cmd == "corrupt":
                self.set_corrupt_every(int(args[0]) if args else 0)
            elif cmd == "latency":
                self.set_latency(float(args[0]) if args else 0.0)
            elif cmd == "unplug":
                self.unplug()
            elif cmd == "replug":
                self.replug()
            elif cmd == "reset":
                self.reset()
            elif cmd == "help":
                return {"ok": True, "commands": _HELP}
            else:
                return {"ok": False, "error": f"unknown command {cmd!r}", "commands": _HELP}
        except (ValueError, IndexError) as exc:
            return {"ok": False, "error": str(exc)}
        return {"ok": True, **self.status()}

    # --- device clock --------------------------------------------------------------------
    def _device_now_us(self) -> int:
        if self.clock == "realtime" and self._thread is not None:
            return max(self._now_us, int((time.monotonic() - self._t0) * 1e6))
        return self._now_us

    def _integrate_to(self, t_us: int) -> None:
        if t_us > self._seg_start_us:
            self._tau_integral += self.core.output_torque_nm * (t_us - self._seg_start_us)
            self._seg_start_us = t_us

    def _note_output(self, before: float | None = None) -> None:
        if before is None or self.core.output_torque_nm != before:
            self.last_output_change_us = self._device_now_us()

    # --- input ---------------------------------------------------------------------------
    def _read_input(self, t_us: int) -> bool:
        """Read what the host sent and run it through the core; True if a COMMAND arrived."""
        if self._master is None:
            return False
        try:
            data = os.read(self._master, 4096)
        except BlockingIOError:
            return False
        except OSError:
            return False  # no slave open right now (EIO): nothing to read
        if not data:
            return False
        self.rx_bytes += len(data)
        self._integrate_to(t_us)
        before_seq, before_tau = self.core.cmd_seq, self.core.output_torque_nm
        before_rate = self.core.rate_hz
        out = self.core.receive(data, t_us)
        self._note_output(before_tau)
        if self.core.rate_hz != before_rate:
            self.rig.retime(1.0 / self.core.rate_hz)
            self._period_us = self.core.period_us
        if out:
            self._transmit(out)
        self._replied = bool(out)
        if self.core.cmd_seq != before_seq:
            wall = time.monotonic()
            if self._last_command_wall is not None:
                gap = wall - self._last_command_wall
                if gap > self.max_command_gap_s and self.core.enabled:
                    self.max_command_gap_s = gap
            self._last_command_wall = wall
            return True
        return False

    def poll(self) -> None:
        """Virtual clock: process what the host sent, at the current device time."""
        with self._lock:
            self._read_input(self._now_us)
            self._flush_tx(time.monotonic())

    # --- the control tick ----------------------------------------------------------------
    def tick(self) -> None:
        """Virtual clock: process input, then advance one period and sample."""
        with self._lock:
            self._read_input(self._now_us)
            self._tick_locked()
            self._flush_tx(time.monotonic())

    def _tick_locked(self) -> None:
        period_us = self._period_us
        t_us = self._now_us + period_us
        self._integrate_to(t_us)
        avg = self._tau_integral / period_us
        self._tau_integral = 0.0
        rig = self.rig
        rig.write(avg)
        rig.advance(rig.dt)
        self._now_us = t_us
        self._ticks += 1
        reading = rig.read()
        codes = np.clip(np.rint(reading.gauge_volts / self.volts_per_code), -32768, 32767)
        inputs = InputFlag.NONE
        if reading.status & DeviceStatus.ADC_CLIPPED:
            inputs |= InputFlag.ADC_CLIPPED
        if self._estop:
            inputs |= InputFlag.ESTOP
        before = self.core.output_torque_nm
        out = self.core.tick(
            t_us & 0xFFFFFFFF, reading.encoder_counts, [int(c) for c in codes], inputs
        )
        self._note_output(before)
        if out and self._master is not None:
            self._transmit(out)

    # --- output --------------------------------------------------------------------------
    def _transmit(self, data: bytes) -> None:
        now = time.monotonic()
        off = 0
        while off + HEADER_LEN <= len(data):
            size = HEADER_LEN + data[off + 2] + CRC_LEN
            frame = data[off : off + size]
            off += size
            self.tx_frames += 1
            if self.silent:
                self.tx_muted += 1
                continue
            if self.corrupt_every and self.tx_frames % self.corrupt_every == 0:
                buf = bytearray(frame)
                pos = int(self._rng.integers(2, len(buf)))  # never the sync: always detectable
                buf[pos] ^= 1 << int(self._rng.integers(0, 8))
                frame = bytes(buf)
                self.tx_corrupted += 1
            if self.latency_s > 0 or self._delayed:
                # FIFO even when the latency was just switched off: a wire does not reorder.
                self._delayed.append((now + self.latency_s, frame))
            else:
                self._queue(frame)
        self._flush_tx(now)

    def _queue(self, frame: bytes) -> None:
        if len(self._txbuf) + len(frame) > _TX_CAP:
            self.tx_dropped += 1  # the host is not reading: a full UART buffer drops frames
            return
        self._txbuf += frame

    def _flush_tx(self, now: float) -> None:
        while self._delayed and self._delayed[0][0] <= now:
            self._queue(self._delayed.popleft()[1])
        if not self._txbuf or self._master is None:
            return
        try:
            n = os.write(self._master, self._txbuf)
        except BlockingIOError:
            return
        except OSError:
            self._txbuf.clear()
            return
        del self._txbuf[:n]

    # --- threads -------------------------------------------------------------------------
    def _drain_wake(self) -> None:
        try:
            while os.read(self._wake_r, 64):
                pass
        except (BlockingIOError, OSError):
            pass

    def _claim_priority(self) -> None:
        """SCHED_FIFO for this (device) thread when asked and allowed: it stands in for an MCU."""
        if self.rt_priority is None or not hasattr(os, "sched_setscheduler"):
            return
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.rt_priority))
            self.rt_effective = True
        except (OSError, ValueError):
            self.rt_effective = False

    def _run_realtime(self) -> None:
        self._claim_priority()
        while not self._stop.is_set():
            with self._lock:
                now = time.monotonic()
                next_wall = self._t0 + (self._now_us + self._period_us) / 1e6
                timeout = next_wall - now
                if self._delayed:
                    timeout = min(timeout, self._delayed[0][0] - now)
                if self._txbuf:
                    timeout = min(timeout, 0.0005)
                master = self._master
                fds = [self._wake_r] + ([master] if master is not None else [])
            # Sleep until shortly before the tick, then poll: a VM wakes a sleeper up to ~1 ms
            # late, which a 1 kHz board cannot afford (an MCU's timer interrupt is exact).
            wait = timeout - _TICK_SPIN_S
            try:
                ready, _, _ = select.select(fds, [], [], wait if wait > 0 else 0.0)
            except (OSError, ValueError):
                ready = []
            if self._wake_r in ready:
                self._drain_wake()
            with self._lock:
                now = time.monotonic()
                self._run_due_ticks(now)
                if master is not None and master in ready and self._master == master:
                    wall_us = int((now - self._t0) * 1e6)
                    # Input belongs to the period after the last tick, never beyond the next.
                    t_us = min(max(self._now_us, wall_us), self._now_us + self._period_us - 1)
                    self._read_input(t_us)
                self._flush_tx(now)

    def _run_due_ticks(self, now: float) -> None:
        next_wall = self._t0 + (self._now_us + self._period_us) / 1e6
        behind = now - next_wall
        if behind > _CATCH_UP_LIMIT_S:
            # Suspended (debugger, overload): do not replay it, jump the schedule.
            self.schedule_jumps += 1
            self._t0 = now - (self._now_us + self._period_us) / 1e6
            behind = 0.0
        while behind >= 0:
            if behind > self._period_us / 1e6:
                self.late_ticks += 1
            if behind > self.max_tick_lateness_s:
                self.max_tick_lateness_s = behind
            t_start = time.monotonic()
            self._tick_locked()
            exec_s = time.monotonic() - t_start
            if exec_s > self.max_tick_exec_s:
                self.max_tick_exec_s = exec_s
            behind = now - (self._t0 + (self._now_us + self._period_us) / 1e6)

    def _run_lockstep(self) -> None:
        self._claim_priority()
        while not self._stop.is_set():
            with self._lock:
                master = self._master
                fds = [self._wake_r] + ([master] if master is not None else [])
            try:
                ready, _, _ = select.select(fds, [], [], 0.05)
            except (OSError, ValueError):
                ready = []
            if self._wake_r in ready:
                self._drain_wake()
            if master is None or master not in ready:
                continue
            with self._lock:
                if self._master != master:
                    continue
                self._replied = False
                commanded = self._read_input(self._now_us)
                if commanded or self._replied:
                    self._tick_locked()
                self._flush_tx(time.monotonic())


_HELP = [
    "status",
    "silence on|off",
    "corrupt N (0 = off)",
    "latency SECONDS",
    "unplug",
    "replug",
    "estop on|off",
    "reset",
    "quit",
]


def _on_off(args: list[str]) -> bool:
    if not args or args[0].lower() not in ("on", "off", "1", "0", "true", "false"):
        raise ValueError("expected on|off")
    return args[0].lower() in ("on", "1", "true")


# --- the CLI -----------------------------------------------------------------------------
def run_emulator(
    link: str | os.PathLike[str] | None = None,
    *,
    rate_hz: int = 1000,
    clock: Clock = "realtime",
    corrupt_every: int = 0,
    latency_s: float = 0.0,
    silent: bool = False,
    silence_after_s: float | None = None,
    drop_after_s: float | None = None,
    drop_for_s: float | None = None,
    backlash_rad: float = 0.0,
    coulomb_friction_nm: float = 0.0,
    delay_s: float = 0.0,
    gauge_noise_v: float = 0.0,
    seed: int | None = 0,
    rt_priority: int | None = None,
    control: TextIO | None = None,
    exit_on_eof: bool = False,
    out: TextIO | None = None,
    info: TextIO | None = None,
) -> int:
    """Run an emulator until ``quit`` on ``control`` or SIGINT/SIGTERM; returns an exit code.

    Prints the port path as the first line of ``out``, then one JSON line per control
    command. ``control`` reaching EOF stops it only with ``exit_on_eof`` (otherwise it keeps
    running until a signal). ``rt_priority`` asks for SCHED_FIFO on the device thread.
    """
    if clock == "virtual":
        raise ValueError("the CLI runs the realtime or lockstep clock")
    out = out or sys.stdout
    info = info or sys.stderr
    actuator = ActuatorOptions(
        backlash_rad=backlash_rad, coulomb_friction_nm=coulomb_friction_nm, delay_s=delay_s
    )
    emu = DeviceEmulator(
        link,
        rate_hz=rate_hz,
        clock=clock,
        actuator=actuator,
        gauge_noise_v=gauge_noise_v,
        seed=seed,
        rt_priority=rt_priority,
    )
    emu.set_corrupt_every(corrupt_every)
    emu.set_latency(latency_s)
    emu.set_silent(silent)
    done = threading.Event()
    timers: list[threading.Timer] = []

    def _schedule(delay: float, fn: Any) -> None:
        t = threading.Timer(delay, fn)
        t.daemon = True
        t.start()
        timers.append(t)

    if silence_after_s is not None:
        _schedule(silence_after_s, lambda: emu.set_silent(True))
    if drop_after_s is not None:
        _schedule(drop_after_s, emu.unplug)
        if drop_for_s is not None:
            _schedule(drop_after_s + drop_for_s, emu.replug)

    previous: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: done.set())
    if rt_priority is not None and hasattr(os, "sched_setscheduler"):
        # The whole process, before any thread starts (threads inherit the policy): a FIFO
        # device thread waiting for the GIL held by a normal-priority thread would invert.
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt_priority))
        except (OSError, ValueError):
            pass
    sys.setswitchinterval(2e-4)  # a thread holding the GIL yields it to the device thread fast
    gc.collect()
    gc.freeze()  # startup objects (numpy, scipy, the model) never trigger a long collection
    try:
        port = emu.start()
        print(port, file=out, flush=True)
        print(
            f"flexlink emulator: {port} -> {emu.pty_name}, {rate_hz} Hz, {clock} clock; "
            f"commands on stdin: {', '.join(_HELP)}",
            file=info,
            flush=True,
        )
        if control is not None:
            reader = threading.Thread(
                target=_control_loop, args=(emu, control, out, done, exit_on_eof), daemon=True
            )
            reader.start()
        while not done.wait(3600.0):  # no periodic wakeups: they would contend for the GIL
            pass
    finally:
        for t in timers:
            t.cancel()
        emu.stop()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0


def _control_loop(
    emu: DeviceEmulator,
    control: TextIO,
    out: TextIO,
    done: threading.Event,
    exit_on_eof: bool = False,
) -> None:
    for line in control:
        if not line.strip():
            continue
        if line.split()[0].lower() in ("quit", "exit"):
            print(json.dumps({"ok": True, "bye": True}), file=out, flush=True)
            done.set()
            return
        print(json.dumps(emu.handle_command(line)), file=out, flush=True)
    # EOF: a child of EmulatorProcess stops with its parent; a backgrounded emulator (no
    # stdin) keeps running until a signal.
    if exit_on_eof:
        done.set()


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="flexlab emulator",
        description="FlexLink DAQ emulator on a pseudo-terminal (protocol v1, SimRig behind).",
    )
    ap.add_argument("--link", help="stable path to symlink to the pty (e.g. /tmp/flexlink0)")
    ap.add_argument(
        "--rate",
        type=int,
        default=1000,
        choices=EMULATOR_RATES_HZ,
        help="default sample rate [Hz] (a host HELLO may change it)",
    )
    ap.add_argument("--clock", choices=("realtime", "lockstep"), default="realtime")
    ap.add_argument(
        "--corrupt-every",
        type=int,
        default=0,
        metavar="N",
        help="flip a bit in every Nth transmitted frame",
    )
    ap.add_argument("--latency-ms", type=float, default=0.0, help="hold every frame this long")
    ap.add_argument("--silent", action="store_true", help="start without answering")
    ap.add_argument("--silence-after", type=float, metavar="S", help="stop answering after S s")
    ap.add_argument("--drop-after", type=float, metavar="S", help="unplug after S s")
    ap.add_argument("--drop-for", type=float, metavar="S", help="replug S s after unplugging")
    ap.add_argument("--backlash", type=float, default=0.0, help="gear backlash [rad]")
    ap.add_argument("--coulomb", type=float, default=0.0, help="hub Coulomb friction [N m]")
    ap.add_argument("--delay-ms", type=float, default=0.0, help="actuator transport delay")
    ap.add_argument("--gauge-noise", type=float, default=0.0, help="gauge noise [V rms]")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-control", action="store_true", help="ignore stdin")
    ap.add_argument("--exit-on-eof", action="store_true", help="quit when stdin closes")
    ap.add_argument(
        "--rt-priority",
        type=int,
        metavar="P",
        help="SCHED_FIFO priority for the device thread (needs CAP_SYS_NICE)",
    )
    return ap


def main(argv: list[str] | None = None) -> int:
    """``flexlab emulator``: print the port path, then obey control lines on stdin."""
    args = build_parser().parse_args(argv)
    return run_emulator(
        args.link,
        rate_hz=args.rate,
        clock=args.clock,
        corrupt_every=args.corrupt_every,
        latency_s=args.latency_ms / 1000.0,
        silent=args.silent,
        silence_after_s=args.silence_after,
        drop_after_s=args.drop_after,
        drop_for_s=args.drop_for,
        backlash_rad=args.backlash,
        coulomb_friction_nm=args.coulomb,
        delay_s=args.delay_ms / 1000.0,
        gauge_noise_v=args.gauge_noise,
        seed=args.seed,
        rt_priority=args.rt_priority,
        control=None if args.no_control else sys.stdin,
        exit_on_eof=args.exit_on_eof,
    )


# --- a child-process handle for tests, benchmarks and the server -------------------------
class EmulatorProcess:
    """An emulator in its own process (its own GIL), driven over its stdin/stdout.

    >>> emu = EmulatorProcess("/tmp/flexlink0", rate_hz=500)   # doctest: +SKIP
    >>> emu.port, emu.command("corrupt 10")["ok"]               # doctest: +SKIP
    """

    def __init__(
        self,
        link: str | os.PathLike[str],
        *,
        rate_hz: int = 1000,
        args: tuple[str, ...] = (),
        rt_priority: int | None = 10,
        timeout_s: float = 20.0,
        python: str = sys.executable,
    ) -> None:
        self.link = Path(link)
        self.timeout_s = timeout_s
        cmd = [python, "-m", "hw.emulator", "--link", str(self.link), "--rate", str(rate_hz)]
        cmd.append("--exit-on-eof")
        if rt_priority is not None:
            cmd += ["--rt-priority", str(rt_priority)]
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[1])
        env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
        self.proc = subprocess.Popen(
            [*cmd, *args],
            env=env,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            bufsize=1,
        )
        self._lines: queue.Queue[str | None] = queue.Queue()
        self._stderr: collections.deque[str] = collections.deque(maxlen=50)
        threading.Thread(target=self._pump, args=(self.proc.stdout, True), daemon=True).start()
        threading.Thread(target=self._pump, args=(self.proc.stderr, False), daemon=True).start()
        first = self._next_line()
        self.port = first.strip()

    def _pump(self, stream: TextIO, is_stdout: bool) -> None:
        for line in stream:
            (self._lines.put if is_stdout else self._stderr.append)(line)
        if is_stdout:
            self._lines.put(None)

    def _next_line(self) -> str:
        try:
            line = self._lines.get(timeout=self.timeout_s)
        except queue.Empty:
            raise TimeoutError(f"emulator did not answer within {self.timeout_s} s") from None
        if line is None:
            raise RuntimeError("emulator exited: " + "".join(self._stderr))
        return line

    def command(self, line: str) -> dict[str, Any]:
        """Send one control line; returns its JSON reply."""
        assert self.proc.stdin is not None
        self.proc.stdin.write(line.strip() + "\n")
        self.proc.stdin.flush()
        return json.loads(self._next_line())

    def status(self) -> dict[str, Any]:
        return self.command("status")

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.command("quit")
                self.proc.wait(timeout=5)
            except (OSError, TimeoutError, RuntimeError, subprocess.TimeoutExpired, ValueError):
                self.proc.kill()
                self.proc.wait(timeout=5)
        for stream in (self.proc.stdin, self.proc.stdout, self.proc.stderr):
            if stream is not None:
                try:
                    stream.close()
                except OSError:
                    pass

    def __enter__(self) -> EmulatorProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


if __name__ == "__main__":
    sys.exit(main())
