"""The ``serial`` backend: a FlexLink DAQ board (or its emulator) on a serial port, via pyserial.

Lifecycle (``hw.base``): configure = open the port, HELLO → CAPABILITIES, wait for the first
SAMPLE; activate = ENABLE (acknowledged by STATUS with AMP_ENABLED); deactivate = COMMAND 0 and
DISABLE (acknowledged); close = CLOSE and release the port. From ERROR (unplugged, silent),
``configure()`` reopens the port by name, so a replugged board works without a restart.

Real-time path. ``read()`` drains whatever the port holds without blocking (one select + one
read), decodes it and returns the newest SAMPLE as a ``Reading``; ``write()`` sends one
COMMAND frame. Both run on the caller's thread, so a busy interpreter cannot delay the data
behind a reader thread waiting for the GIL. A small idle thread drains the port only when
nobody has read for ``idle_poll_s`` (keeps buffers empty and link counters honest while
INACTIVE).

Link supervision, counted in ``link_stats``:
- corrupted frames: CRC or framing errors from the decoder (the frame is dropped);
- lost frames: gaps in the device's sequence numbers;
- late frames: the newest SAMPLE of a drain is more than ``late_after_periods`` older than the
  best case seen (device timestamps mapped onto the host clock by a min-filter that follows
  crystal drift); older samples of the same drain were superseded by a late reader, not late;
- a late or lost frame is ridden through: ``read()`` returns the newest SAMPLE with its own
  device timestamp (a repeat when nothing new came; counted as ``repeated_reads``), and the
  estimator and observer work on that timestamp. The newest sample's *age* is how long ago it
  was due at the best-case delay (time since its arrival + its delay above the best case);
  only when it exceeds ``stale_after_s`` (20 ms by default, the sustained-staleness bound of
  hw/PROTOCOL.md section 7) is a reading flagged ``STALE`` (unusable: the loop faults); while
  so stale, ``write()`` sends 0 N m whatever it is asked, and the first stale read already
  sends it;
- no frame at all for ``lost_after_s``, or an I/O error (cable pulled): ``DeviceLostError``.

Lockstep (``lockstep=True``, emulated boards only): the driver's clock becomes a stepped one and
``advance(dt)`` waits for the board's answer to the last COMMAND before stepping it, so the
lead's ``ControlLoop(virtual_time=True)`` runs the whole serial path offline and exactly.

Calibration: volts = code × ``gauge_volts_per_code`` (from CAPABILITIES); strain =
(volts − ``gauge_offset_v``) / volts-per-strain, taken from ``volts_per_strain`` if given, else
from the device's CAPABILITIES, else from ``params``.
"""

from __future__ import annotations

import math
import os
import select
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import serial

from controlcore.params import FlexLinkParams
from controlcore.signals import DeviceStatus, Reading

from .base import BackendError, BackendState, Capabilities, DeviceLostError, HardwareBackend
from .device import elapsed_us
from .protocol import (
    PROTOCOL_VERSION,
    CapsFlag,
    Close,
    Command,
    Decoder,
    DeviceCaps,
    Disable,
    Enable,
    FaultCode,
    FaultReport,
    Frame,
    Hello,
    Message,
    MsgType,
    ProtocolError,
    Sample,
    StatusReport,
    encode,
    parse,
)

__all__ = ["SerialRig", "SteppedClock", "LINK_STAT_KEYS"]

#: Keys of ``SerialRig.link_stats`` (all counters restart at configure()).
LINK_STAT_KEYS = (
    "frames",  # valid frames received
    "samples",  # SAMPLE frames received
    "crc_errors",  # frames rejected for a CRC mismatch
    "framing_errors",  # headers rejected (type/length) or payloads that did not parse
    "bytes_skipped",  # bytes outside valid frames
    "lost",  # device frames missing by sequence gaps
    "late",  # newest SAMPLEs of a drain that were late_after_periods older than the best case
    "repeated_reads",  # reads that found no new SAMPLE (ridden through on the old one)
    "stale_reads",  # readings flagged STALE (no fresh sample for more than stale_after_s)
    "age_max_s",  # [s] the oldest newest-sample a read returned (age as in stale_after_s)
    "commands_sent",  # COMMAND frames written
    "writes_suppressed",  # write() calls that sent 0 N m because the link was stale
    "device_faults",  # FAULT frames received
    "backlog_flushes",  # reads that skipped an old backlog (after a long pause)
    "out_of_order",  # SAMPLEs older than the newest one (ignored)
    "rtt_last_s",  # [s] COMMAND → first SAMPLE echoing its sequence number
    "rtt_max_s",  # [s]
    "delay_excess_max_s",  # [s] worst one-way delay above the best case (newest samples)
)

_HOST_ONLY = DeviceStatus.STALE | DeviceStatus.DISCONNECTED
_CREEP = 2e-4  # [s/s] the delay floor may rise this fast (clock drift, 200 ppm)


class SteppedClock:
    """A clock [s] that moves only when stepped (lockstep mode and tests)."""

    def __init__(self, t0: float = 0.0) -> None:
        self.t = float(t0)

    def __call__(self) -> float:
        return self.t

    def advance(self, dt: float) -> None:
        self.t += dt


_BACKLOG_BYTES = 2048  # a drain larger than this is an old backlog: keep only its tail
_BACKLOG_TAIL = 512
_RTT_SLOTS = 256
_TX_BACKLOG_LIMIT = 4096  # [bytes] unsent output beyond this: the device stopped reading


class SerialRig(HardwareBackend):
    """A rig behind a FlexLink DAQ board on ``port`` (a device path or the emulator's link)."""

    def __init__(
        self,
        port: str,
        *,
        rate_hz: float = 1000.0,
        baudrate: int = 1_000_000,
        params: FlexLinkParams | None = None,
        volts_per_strain: float | Sequence[float] | None = None,
        gauge_offset_v: float | Sequence[float] = 0.0,
        hello_timeout_s: float = 2.5,
        ack_timeout_s: float = 0.5,
        stale_after_s: float = 0.02,
        late_after_periods: float = 2.0,
        lost_after_s: float = 0.1,
        idle_poll_s: float = 0.01,
        clock: Callable[[], float] | None = None,
        lockstep: bool = False,
    ) -> None:
        super().__init__()
        if not port:
            raise ValueError("port is required (e.g. /dev/ttyACM0 or the emulator's link)")
        rate = float(rate_hz)
        if not (math.isfinite(rate) and rate > 0 and abs(rate - round(rate)) < 1e-9):
            raise ValueError(f"rate_hz must be a positive whole number of Hz, got {rate_hz}")
        for name, v in (
            ("hello_timeout_s", hello_timeout_s),
            ("ack_timeout_s", ack_timeout_s),
            ("stale_after_s", stale_after_s),
            ("late_after_periods", late_after_periods),
            ("lost_after_s", lost_after_s),
            ("idle_poll_s", idle_poll_s),
        ):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v}")
        if not rate * stale_after_s >= 1.0:
            raise ValueError("stale_after_s must be >= one period (a fresh sample is one period)")
        if stale_after_s >= lost_after_s:
            raise ValueError("stale_after_s must be below lost_after_s")
        self.port = port
        self.rate_hz = int(round(rate))
        self.period_s = 1.0 / self.rate_hz
        self.baudrate = int(baudrate)
        self.params = params
        self._vps_option = volts_per_strain
        self._offset_option = gauge_offset_v
        self.hello_timeout_s = float(hello_timeout_s)
        self.ack_timeout_s = float(ack_timeout_s)
        self.stale_after_s = float(stale_after_s)
        self.late_after_s = late_after_periods * self.period_s
        self.lost_after_s = float(lost_after_s)
        self.idle_poll_s = float(idle_poll_s)
        # The clock that dates arrivals and judges staleness [s]: time.monotonic() on a real
        # link; a stepped clock in lockstep mode (or one a test injects). Lifecycle timeouts
        # are always wall time.
        self.lockstep = bool(lockstep)
        if clock is None:
            clock = SteppedClock() if self.lockstep else time.monotonic
        self._clock = clock

        self._ser: serial.Serial | None = None
        self._lock = threading.Lock()
        self._idle_stop = threading.Event()
        self._idle_thread: threading.Thread | None = None
        self.device_caps: DeviceCaps | None = None
        self.last_fault: FaultReport | None = None
        self.last_status: StatusReport | None = None
        self._reset_session()

    # --- session state -------------------------------------------------------------------
    def _reset_session(self) -> None:
        self._decoder = Decoder()
        self._tx_seq = 0
        self.last_command_seq: int | None = None  # SEQ of the last COMMAND frame sent
        self._rx_expect: int | None = None
        self._caps_msg: DeviceCaps | None = None
        self._latest: Sample | None = None
        self._latest_seen = 0.0  # [s] host time the newest SAMPLE was first seen
        self._latest_excess = 0.0  # [s] its one-way delay above the floor
        self._latest_t = 0.0  # [s] its device time (unwrapped)
        self._returned: Sample | None = None  # the sample the last read() returned
        self._last_rx = 0.0  # [s] host time of the last valid frame
        self._last_drain_wall = 0.0  # [s] wall time of the last drain (idle thread)
        self._t_hi = 0  # unwrapping of the device µs clock
        self._t_last_us: int | None = None
        self._floor: float | None = None  # [s] min of (host − device) time, with creep
        self._floor_t = 0.0
        self._anchor: float | None = None  # [s] host − device at the first SAMPLE (Reading.t)
        self._acks: dict[int, StatusReport] = {}
        self._link_error: BaseException | None = None
        self._tx_pending = bytearray()
        self._stale = False
        self._errors_seen = 0
        self._cmd_sent = [(-1, 0.0)] * _RTT_SLOTS
        self._last_echo = -1
        self._vpc = 0.0
        self._rad_per_count = 0.0
        self._torque_limit = 0.0
        self._vps = np.ones(0)
        self._offset_v = np.zeros(0)
        self._stats: dict[str, float] = {k: 0 for k in LINK_STAT_KEYS}

    @property
    def link_stats(self) -> dict[str, float]:
        """Link counters since configure() (see ``LINK_STAT_KEYS``), plus the decoder's."""
        with self._lock:
            out = dict(self._stats)
            d = self._decoder
            out["crc_errors"] = d.crc_errors
            out["framing_errors"] = d.framing_errors + self._stats["framing_errors"]
            out["bytes_skipped"] = d.bytes_skipped
        return out

    @property
    def device_torque_nm(self) -> float:
        """The output torque [N m] the device reported in its newest SAMPLE."""
        return self._latest.torque_nm if self._latest is not None else 0.0

    # --- port I/O ------------------------------------------------------------------------
    def _open(self) -> None:
        self._ser = serial.Serial(
            port=self.port,
            baudrate=self.baudrate,
            timeout=0,  # reads never block; writes go through _send (non-blocking)
            exclusive=True,
        )
        self._ser.reset_input_buffer()

    def _release(self) -> None:
        self._idle_stop.set()
        t = self._idle_thread
        if t is not None and t is not threading.current_thread():
            t.join(timeout=1.0)
        self._idle_thread = None
        with self._lock:
            ser, self._ser = self._ser, None
        if ser is not None:
            try:
                ser.close()
            except Exception:  # noqa: BLE001 - a dead port may fail to close; it is gone anyway
                pass

    def _send(self, msg: Message) -> int:
        """Queue one frame and write what the port takes now; returns its sequence number.

        Never blocks: bytes the OS does not accept yet stay pending and go out first on the
        next call (pyserial's own timed write waits for writability *after* writing, which
        stalls on a busy pty). A device that stops reading shows up as a growing backlog.
        """
        with self._lock:
            ser = self._ser
            if ser is None:
                raise DeviceLostError("port is closed")
            seq = self._tx_seq
            self._tx_seq = (seq + 1) & 0xFFFF
            if len(self._tx_pending) > _TX_BACKLOG_LIMIT:
                raise DeviceLostError(
                    f"device is not reading: {len(self._tx_pending)} bytes not accepted"
                )
            self._tx_pending += encode(msg, seq)
            self._flush_tx(ser)
            if isinstance(msg, Command):
                self.last_command_seq = seq
                self._cmd_sent[seq % _RTT_SLOTS] = (seq, self._clock())
                self._stats["commands_sent"] += 1
        return seq

    def _flush_tx(self, ser: serial.Serial) -> None:
        if not self._tx_pending:
            return
        try:
            n = os.write(ser.fileno(), self._tx_pending)
        except BlockingIOError:
            return
        except OSError as exc:
            raise serial.SerialException(f"write failed: {exc}") from exc
        del self._tx_pending[:n]

    def _drain(self) -> None:
        """Read what the port holds (non-blocking) and handle every frame in it."""
        with self._lock:
            ser = self._ser
            if ser is None:
                return
            try:
                self._flush_tx(ser)
                data = ser.read(4096)
                if len(data) >= 4095:  # a tty hands out at most 4095 bytes per read
                    chunks = [data]
                    while len(data) >= 4095 and sum(map(len, chunks)) < 1 << 16:
                        data = ser.read(4096)
                        chunks.append(data)
                    data = b"".join(chunks)
            except (OSError, serial.SerialException) as exc:
                self._link_error = exc
                return
            now = self._clock()
            self._last_drain_wall = time.monotonic()
            if not data:
                return
            if len(data) > _BACKLOG_BYTES:
                # An old backlog (nobody read for a while): decode only its tail, uncounted.
                self._stats["backlog_flushes"] += 1
                data = data[-_BACKLOG_TAIL:]
                self._decoder.resync()
                self._rx_expect = None
            before = self._latest
            for frame in self._decoder.feed(data):
                self._handle(frame, now)
            latest = self._latest
            if latest is not before and latest is not None:
                # Lateness is judged on the newest sample of a drain: older ones in the same
                # drain were superseded (the host read late), not delivered late.
                st = self._stats
                excess = self._latest_excess
                if excess > self.late_after_s:
                    st["late"] += 1
                if excess > st["delay_excess_max_s"]:
                    st["delay_excess_max_s"] = excess

    def _wait_for(self, done: Callable[[], bool], timeout_s: float) -> bool:
        """Bounded poll: drain until ``done()`` or the timeout (used off the real-time path)."""
        deadline = time.monotonic() + timeout_s
        while True:
            self._drain()
            if self._link_error is not None:
                raise DeviceLostError(f"serial link lost: {self._link_error}")
            if done():
                return True
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            ser = self._ser
            if ser is None:
                return False
            try:
                select.select([ser.fileno()], [], [], min(left, 0.01))
            except (OSError, ValueError, TypeError):
                time.sleep(min(left, 0.001))

    # --- frame handling (lock held) ------------------------------------------------------
    def _handle(self, frame: Frame, now: float) -> None:
        if self._caps_msg is None and frame.type != MsgType.CAPABILITIES:
            # Before this session's CAPABILITIES every frame belongs to an earlier session (a
            # STATUS answering the last host's CLOSE can arrive after the port was flushed, and
            # its ack_seq would collide with this session's SEQ numbers, which restart at 0).
            return
        st = self._stats
        st["frames"] += 1
        self._last_rx = now
        if self._rx_expect is not None:
            gap = (frame.seq - self._rx_expect) & 0xFFFF
            if 0 < gap < 0x8000:
                st["lost"] += gap
        self._rx_expect = (frame.seq + 1) & 0xFFFF
        try:
            msg = parse(frame)
        except ProtocolError:
            st["framing_errors"] += 1
            return
        if frame.type == MsgType.SAMPLE:
            self._on_sample(msg, now)  # type: ignore[arg-type]
        elif frame.type == MsgType.STATUS:
            self.last_status = msg  # type: ignore[assignment]
            self._acks[msg.ack_seq] = msg  # type: ignore[attr-defined]
            if len(self._acks) > 16:
                self._acks.pop(next(iter(self._acks)))
        elif frame.type == MsgType.FAULT:
            st["device_faults"] += 1
            self.last_fault = msg  # type: ignore[assignment]
        elif frame.type == MsgType.CAPABILITIES:
            self._caps_msg = msg  # type: ignore[assignment]

    def _on_sample(self, s: Sample, now: float) -> None:
        st = self._stats
        if self._t_last_us is not None and elapsed_us(s.t_us, self._t_last_us) <= 0:
            st["out_of_order"] += 1  # older than the newest: never let time run backwards
            return
        st["samples"] += 1
        # Unwrap the 32-bit µs clock.
        if self._t_last_us is not None and s.t_us < self._t_last_us - 0x8000_0000:
            self._t_hi += 1 << 32
        self._t_last_us = s.t_us
        t_dev = (self._t_hi + s.t_us) * 1e-6
        # Delay floor: min over (host − device), allowed to creep up to follow drift.
        d = now - t_dev
        if self._floor is None:
            self._floor = d
            self._anchor = d
        else:
            self._floor += (now - self._floor_t) * _CREEP
            if d < self._floor:
                self._floor = d
        self._floor_t = now
        excess = d - self._floor
        if s.cmd_seq != self._last_echo:
            self._last_echo = s.cmd_seq
            sent_seq, sent_t = self._cmd_sent[s.cmd_seq % _RTT_SLOTS]
            if sent_seq == s.cmd_seq:
                rtt = now - sent_t
                st["rtt_last_s"] = rtt
                if rtt > st["rtt_max_s"]:
                    st["rtt_max_s"] = rtt
        self._latest = s
        self._latest_seen = now
        self._latest_excess = excess
        self._latest_t = t_dev

    # --- idle drain ----------------------------------------------------------------------
    def _idle_loop(self) -> None:
        while not self._idle_stop.wait(self.idle_poll_s):
            if time.monotonic() - self._last_drain_wall >= self.idle_poll_s:
                self._drain()
            if self._link_error is not None:
                return

    # --- lifecycle hooks -----------------------------------------------------------------
    def _do_configure(self) -> Capabilities:
        self._release()
        self._reset_session()
        self._open()
        deadline = time.monotonic() + self.hello_timeout_s
        # Retry HELLO: a Mega resets when the port opens and its bootloader runs ~1-2 s.
        while self._caps_msg is None:
            left = deadline - time.monotonic()
            if left <= 0:
                raise DeviceLostError(
                    f"no CAPABILITIES from {self.port} within {self.hello_timeout_s} s "
                    "(is it a FlexLink board? right baud rate?)"
                )
            self._send(Hello(rate_hz=self.rate_hz))
            self._wait_for(lambda: self._caps_msg is not None, min(left, 0.25))
        caps = self._caps_msg
        if caps.protocol_version != PROTOCOL_VERSION:
            raise BackendError(
                f"device speaks protocol v{caps.protocol_version}, this driver v{PROTOCOL_VERSION}"
            )
        if caps.rate_hz != self.rate_hz:
            raise BackendError(
                f"device refused {self.rate_hz} Hz (runs at {caps.rate_hz} Hz); "
                f"it supports {list(caps.rates_hz)} Hz"
            )
        if self.lockstep and not caps.flags & CapsFlag.EMULATED:
            raise BackendError("lockstep (virtual time) needs an emulated board: hardware is real")
        self.device_caps = caps
        self._torque_limit = caps.torque_limit_nm
        self._calibrate(caps)
        if not self._wait_for(lambda: self._latest is not None, 0.25 + 5 * self.period_s):
            raise DeviceLostError(f"device at {self.port} answered HELLO but sends no SAMPLE")
        self._idle_stop = threading.Event()
        self._idle_thread = threading.Thread(
            target=self._idle_loop, name=f"serial-idle {self.port}", daemon=True
        )
        self._idle_thread.start()
        return Capabilities(
            name="serial",
            n_gauges=caps.n_gauges,
            gauge_positions_m=tuple(caps.gauge_positions_m),
            encoder_counts_per_rev=caps.encoder_counts_per_rev,
            torque_limit_nm=caps.torque_limit_nm,
            rates_hz=(float(caps.rate_hz),),
            realtime=not self.lockstep,
            device=self.port,
            firmware=f"{caps.name} (protocol v{caps.protocol_version})",
            extra={
                "device_id": caps.device_id,
                "device_rates_hz": list(caps.rates_hz),
                "watchdog_s": caps.watchdog_ms / 1000.0,
                "stale_after_s": self.stale_after_s,
                "gauge_volts_per_code": caps.gauge_volts_per_code,
                "gauge_volts_per_strain": [float(v) for v in self._vps],
                "emulated": bool(caps.flags & CapsFlag.EMULATED),
                "lockstep": self.lockstep,
                "baudrate": self.baudrate,
            },
        )

    def _calibrate(self, caps: DeviceCaps) -> None:
        n = caps.n_gauges
        if self._vps_option is not None:
            vps = np.broadcast_to(np.asarray(self._vps_option, dtype=float), (n,))
        elif all(v > 0 for v in caps.gauge_volts_per_strain):
            vps = np.asarray(caps.gauge_volts_per_strain, dtype=float)
        elif self.params is not None:
            vps = np.full(n, self.params.strain_to_volts)
        else:
            raise BackendError("no volts-per-strain calibration from the device or params")
        if not np.all(np.isfinite(vps)) or np.any(vps == 0):
            raise BackendError("volts-per-strain calibration must be finite and non-zero")
        self._vps = vps.copy()
        self._offset_v = np.broadcast_to(np.asarray(self._offset_option, dtype=float), (n,)).copy()
        if not (math.isfinite(caps.gauge_volts_per_code) and caps.gauge_volts_per_code > 0):
            raise BackendError("device reports an invalid gauge ADC scale")
        self._vpc = caps.gauge_volts_per_code
        if caps.encoder_counts_per_rev < 4:
            raise BackendError("device reports fewer than 4 encoder counts per revolution")
        self._rad_per_count = 2.0 * math.pi / caps.encoder_counts_per_rev

    def _request(self, msg: Message, what: str, timeout: float | None = None) -> StatusReport:
        """Send and wait (bounded) for the STATUS acknowledging it; off the real-time path."""
        with self._lock:
            self._acks.pop(self._tx_seq, None)  # an old answer must not pass for this one
        seq = self._send(msg)
        timeout = self.ack_timeout_s if timeout is None else timeout
        if not self._wait_for(lambda: seq in self._acks, timeout):
            raise DeviceLostError(f"device did not acknowledge {what} within {timeout:.3f} s")
        return self._acks.pop(seq)

    def _do_activate(self) -> None:
        status = self._request(Enable(), "ENABLE")
        if not status.status & DeviceStatus.AMP_ENABLED:
            raise BackendError(
                f"device refused ENABLE: status {DeviceStatus(status.status & 0xFF)!r}, "
                f"fault {FaultCode(status.fault_code).name}"
            )
        self._stale = False
        self._wait_sample_after(status)

    def _do_deactivate(self) -> None:
        self._send(Command(0.0))
        # A link already known silent gets a short wait, not the full timeout: deactivate()
        # after a FAULT runs in the loop thread and must not stall it for long.
        timeout = min(self.ack_timeout_s, max(0.02, 5 * self.period_s)) if self._stale else None
        status = self._request(Disable(), "DISABLE", timeout)
        if status.status & DeviceStatus.AMP_ENABLED:
            raise BackendError("device still reports the amplifier enabled after DISABLE")
        self._wait_sample_after(status)

    def _wait_sample_after(self, ack: StatusReport) -> None:
        """Bounded wait for a SAMPLE taken after ``ack``, so the next read() shows the new
        state (samples already in flight were taken before it)."""

        def newer() -> bool:
            s = self._latest
            return s is not None and elapsed_us(s.t_us, ack.t_us) > 0

        self._wait_for(newer, min(self.ack_timeout_s, 5 * self.period_s + 0.02))

    def _do_safe(self) -> None:
        if self._ser is None:
            return
        for msg in (Command(0.0), Disable()):
            try:
                self._send(msg)
            except Exception:  # noqa: BLE001 - best effort; the device watchdog covers the rest
                return

    def _do_close(self) -> None:
        if self._ser is not None and self._link_error is None:
            try:
                self._send(Close())
            except Exception:  # noqa: BLE001 - closing a dead link must not raise
                pass
        self._release()

    # --- real-time path ------------------------------------------------------------------
    def _do_read(self) -> Reading:
        """Newest SAMPLE as a Reading; never blocks (real-time path)."""
        self._drain()
        if self._link_error is not None:
            raise DeviceLostError(f"serial link lost: {self._link_error}")
        s = self._latest
        if s is None:  # pragma: no cover - configure() waits for the first SAMPLE
            raise DeviceLostError("no SAMPLE received yet")
        now = self._clock()
        silent_for = now - self._last_rx
        if silent_for > self.lost_after_s:
            raise DeviceLostError(
                f"no frame from {self.port} for {silent_for * 1e3:.0f} ms (device silent)"
            )
        status = DeviceStatus(s.status & 0xFF) & ~_HOST_ONLY
        st = self._stats
        if s is self._returned:
            st["repeated_reads"] += 1  # nothing new yet: ridden through on its own timestamp
        self._returned = s
        # Age: how long ago this sample was due at the link's best-case delay.
        age = now - self._latest_seen + self._latest_excess
        if age > st["age_max_s"]:
            st["age_max_s"] = age
        if age > self.stale_after_s + 1e-9:  # (1 ns: a stepped clock's rounding)
            status |= DeviceStatus.STALE
            st["stale_reads"] += 1
            if not self._stale:
                self._stale = True
                if self.state is BackendState.ACTIVE:
                    self._send(Command(0.0))  # the safe command, before anyone asks
        else:
            self._stale = False
        errors = self._decoder.crc_errors + self._decoder.framing_errors
        if errors != self._errors_seen:
            self._errors_seen = errors
            status |= DeviceStatus.COMM_ERROR
        volts = np.asarray(s.gauge_codes, dtype=float) * self._vpc
        return Reading(
            t=self._latest_t + (self._anchor or 0.0),
            hub_angle=s.encoder_counts * self._rad_per_count,
            strains=(volts - self._offset_v) / self._vps,
            encoder_counts=s.encoder_counts,
            gauge_volts=volts,
            status=status,
            seq=int(self._stats["samples"]),
        )

    def _do_write(self, torque_nm: float) -> None:
        """Send one COMMAND (clamped to the device limit; 0 while the link is stale)."""
        if self._link_error is not None:
            raise DeviceLostError(f"serial link lost: {self._link_error}")
        limit = self._torque_limit
        tau = limit if torque_nm > limit else (-limit if torque_nm < -limit else torque_nm)
        if self._stale:
            tau = 0.0
            self._stats["writes_suppressed"] += 1
        self._send(Command(tau))

    # --- time ----------------------------------------------------------------------------
    def now(self) -> float:
        """The driver's clock [s]: monotonic on a real link, stepped in lockstep mode."""
        return self._clock()

    def advance(self, dt: float) -> None:
        """Lockstep mode: wait for the board's answer to the last COMMAND, then step the clock.

        A lockstep board ticks once per COMMAND, so after this the next ``read()`` sees the
        sample taken one period after the command, exactly as a virtual-time sim would. On a
        real-time link this does nothing (time passes by itself).
        """
        if not self.lockstep:
            return
        if self.state is BackendState.ACTIVE and self.last_command_seq is not None:
            self.wait_echo(5.0)  # offline by nature: a busy machine only makes it slower
        step = getattr(self._clock, "advance", None)
        if step is not None:
            step(dt)

    def wait_echo(self, timeout_s: float = 0.1) -> float | None:
        """Wait (bounded) until a SAMPLE echoes the last COMMAND; its round trip [s] or None.

        Off the real-time path: for lockstep emulation, benchmarks and tests.
        """
        seq = self.last_command_seq
        if seq is None:
            return None

        def echoed() -> bool:
            s = self._latest
            return s is not None and s.cmd_seq == seq

        if not self._wait_for(echoed, timeout_s):
            return None
        return self._stats["rtt_last_s"]

    def describe(self) -> dict[str, Any]:
        """Port, state, device capabilities and link counters (for the server's status)."""
        return {
            "port": self.port,
            "state": self.state.value,
            "rate_hz": self.rate_hz,
            "link_stats": self.link_stats,
            "last_fault": None if self.last_fault is None else FaultCode(self.last_fault.code).name,
        }
