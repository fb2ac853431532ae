"""The device side of the FlexLink protocol as a pure state machine (no I/O, no clock).

``DeviceCore`` is what a DAQ board runs between its UART and its timer interrupt: it consumes
received bytes and control ticks, tracks the session (streaming, amplifier enable, latched
faults, the 50 ms command watchdog) and returns the bytes to transmit. The emulator drives it
with a SimRig; ``hw/firmware/src/flexlink_device.c`` is the same logic in C for the Arduino,
and both produce identical bytes for the session vectors in
``hw/firmware/vectors/flexlink_v1.txt``.

Time is the device clock ``now_us`` [µs] (uint32, wraps); elapsed times use the wrap-safe
signed 32-bit difference. Behaviour is specified in ``hw/PROTOCOL.md`` §5.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from controlcore.signals import DeviceStatus

from .protocol import (
    WATCHDOG_US,
    Close,
    Command,
    Decoder,
    DeviceCaps,
    Disable,
    Enable,
    FaultCode,
    FaultReport,
    Frame,
    GetStatus,
    Hello,
    Message,
    ProtocolError,
    Sample,
    StatusReport,
    encode,
    f32,
    parse,
)

__all__ = ["DeviceConfig", "DeviceCore", "InputFlag", "elapsed_us"]


class InputFlag(enum.IntFlag):
    """What the board's hardware reports to the core at each tick."""

    NONE = 0
    ESTOP = 1 << 0  # emergency-stop input active
    AMP_FAULT = 1 << 1  # amplifier fault input active
    ADC_CLIPPED = 1 << 2  # a gauge channel sits on an ADC rail this tick
    ENCODER_ERROR = 1 << 3  # the quadrature decoder saw an impossible transition


#: Fault inputs: (input flag, fault code, status bit latched while the input is active).
_FAULT_INPUTS = (
    (InputFlag.ESTOP, FaultCode.ESTOP, DeviceStatus.DEVICE_FAULT),
    (InputFlag.AMP_FAULT, FaultCode.AMP_FAULT, DeviceStatus.DEVICE_FAULT),
    (InputFlag.ENCODER_ERROR, FaultCode.ENCODER, DeviceStatus.ENCODER_FAULT),
)
_DISABLING_INPUTS = InputFlag.ESTOP | InputFlag.AMP_FAULT | InputFlag.ENCODER_ERROR


def elapsed_us(now_us: int, then_us: int) -> int:
    """now − then on a wrapping uint32 µs clock, as a signed 32-bit number."""
    d = (now_us - then_us) & 0xFFFFFFFF
    return d - 0x1_0000_0000 if d & 0x8000_0000 else d


def _sat(x: int, top: int) -> int:
    return x if x < top else top


@dataclass(frozen=True)
class DeviceConfig:
    """What a board knows about itself (firmware constants or emulator options)."""

    gauge_positions_m: tuple[float, ...] = (0.094436, 0.355912, 0.641662)  # [m]
    gauge_volts_per_strain: tuple[float, ...] = (1312.5, 1312.5, 1312.5)  # [V/strain]
    gauge_volts_per_code: float = 20.0 / 65536  # [V/code]
    encoder_counts_per_rev: int = 4096  # [counts/rev]
    torque_limit_nm: float = 5.0  # [N m]
    rates_hz: tuple[int, ...] = (250, 500, 1000, 2000)  # [Hz], each must divide 1 MHz
    default_rate_hz: int = 1000  # [Hz]
    device_id: int = 0
    name: str = "flexlink"
    flags: int = 0  # CapsFlag

    def __post_init__(self) -> None:
        if len(self.gauge_positions_m) != len(self.gauge_volts_per_strain):
            raise ValueError("one volts-per-strain calibration per gauge position is needed")
        if self.default_rate_hz not in self.rates_hz:
            raise ValueError("default_rate_hz must be one of rates_hz")
        for r in self.rates_hz:
            if r <= 0 or 1_000_000 % r:
                raise ValueError(f"rate {r} Hz does not divide 1 MHz (integer µs period)")
        # Everything the device stores as float32 is rounded once, here.
        object.__setattr__(self, "torque_limit_nm", f32(self.torque_limit_nm))

    @property
    def n_gauges(self) -> int:
        return len(self.gauge_positions_m)

    def caps(self, rate_hz: int) -> DeviceCaps:
        return DeviceCaps(
            rate_hz=rate_hz,
            encoder_counts_per_rev=self.encoder_counts_per_rev,
            torque_limit_nm=self.torque_limit_nm,
            gauge_volts_per_code=self.gauge_volts_per_code,
            rates_hz=tuple(self.rates_hz),
            gauge_positions_m=tuple(self.gauge_positions_m),
            gauge_volts_per_strain=tuple(self.gauge_volts_per_strain),
            device_id=self.device_id,
            name=self.name,
            flags=self.flags,
        )


class DeviceCore:
    """The protocol state machine of a FlexLink DAQ board.

    ``receive(data, now_us)`` and ``tick(now_us, counts, codes, inputs)`` return the bytes the
    board must transmit. ``output_torque_nm`` is what the board must drive to the amplifier
    after each call (0 whenever disabled).
    """

    def __init__(self, config: DeviceConfig | None = None) -> None:
        self.config = config or DeviceConfig()
        self.decoder = Decoder()
        self.tx_seq = 0
        self.watchdog_trips = 0
        self.power_up()

    def power_up(self) -> None:
        """State after reset: silent, disabled, default rate (counters of the link restart)."""
        self.decoder = Decoder()
        self.tx_seq = 0
        self.watchdog_trips = 0
        self.streaming = False
        self.enabled = False
        self.rate_hz = self.config.default_rate_hz
        self.latched = DeviceStatus.OK
        self.fault_code = FaultCode.NONE
        self.command_nm = 0.0
        self.cmd_seq = 0
        self.last_cmd_us = 0
        self.output_torque_nm = 0.0
        self.rx_lost = 0
        self._rx_expect: int | None = None
        self._errors_reported = 0
        self._inputs = InputFlag.NONE

    # --- derived -------------------------------------------------------------------------
    @property
    def period_us(self) -> int:
        return 1_000_000 // self.rate_hz

    @property
    def status(self) -> DeviceStatus:
        s = self.latched
        if self.enabled:
            s |= DeviceStatus.AMP_ENABLED
        return s

    # --- transmit ------------------------------------------------------------------------
    def _send(self, msg: Message, out: bytearray) -> None:
        out += encode(msg, self.tx_seq)
        self.tx_seq = (self.tx_seq + 1) & 0xFFFF

    def _status_report(self, ack_seq: int, now_us: int) -> StatusReport:
        d = self.decoder
        return StatusReport(
            status=int(self.status),
            ack_seq=ack_seq,
            t_us=now_us,
            rx_crc_errors=_sat(d.crc_errors, 0xFFFF),
            rx_framing_errors=_sat(d.framing_errors, 0xFFFF),
            rx_lost=_sat(self.rx_lost, 0xFFFF),
            watchdog_trips=_sat(self.watchdog_trips, 0xFF),
            fault_code=int(self.fault_code),
        )

    def _disable(self) -> None:
        self.enabled = False
        self.command_nm = 0.0
        self.output_torque_nm = 0.0

    def _clear_latches(self, *, encoder: bool) -> None:
        """Host acknowledgement: clear latched faults whose cause is gone."""
        keep = DeviceStatus.OK
        if self._inputs & (InputFlag.ESTOP | InputFlag.AMP_FAULT):  # cause still present
            keep |= DeviceStatus.DEVICE_FAULT
        if not encoder and self.latched & DeviceStatus.ENCODER_FAULT:
            keep |= DeviceStatus.ENCODER_FAULT
        self.latched &= keep
        if not self.latched:
            self.fault_code = FaultCode.NONE

    # --- receive -------------------------------------------------------------------------
    def receive(self, data: bytes, now_us: int) -> bytes:
        """Bytes from the host at device time ``now_us``; returns the replies to transmit."""
        out = bytearray()
        for frame in self.decoder.feed(data):
            self._handle(frame, now_us & 0xFFFFFFFF, out)
        return bytes(out)

    def _handle(self, frame: Frame, now_us: int, out: bytearray) -> None:
        if frame.type >= 0x80:
            return  # a device→host type reaching the device: ignore (echo, loopback)
        try:
            msg = parse(frame)
        except ProtocolError:
            return
        # Sequence gaps from the host (a HELLO restarts the reference).
        if isinstance(msg, Hello) or self._rx_expect is None:
            self._rx_expect = (frame.seq + 1) & 0xFFFF
        else:
            gap = (frame.seq - self._rx_expect) & 0xFFFF
            if gap < 0x8000:
                self.rx_lost += gap
            self._rx_expect = (frame.seq + 1) & 0xFFFF

        if isinstance(msg, Command):
            tau = msg.torque_nm
            if self.enabled and math.isfinite(tau):
                lim = self.config.torque_limit_nm
                self.command_nm = lim if tau > lim else (-lim if tau < -lim else tau)
                self.cmd_seq = frame.seq
                self.last_cmd_us = now_us
                self.output_torque_nm = self.command_nm
            return
        if isinstance(msg, Hello):
            self._disable()
            self._clear_latches(encoder=True)
            if msg.rate_hz in self.config.rates_hz:
                self.rate_hz = msg.rate_hz
            elif msg.rate_hz == 0:
                self.rate_hz = self.config.default_rate_hz
            self.cmd_seq = 0
            self.streaming = True
            self._send(self.config.caps(self.rate_hz), out)
            return
        if isinstance(msg, Enable):
            self._clear_latches(encoder=False)
            if self.latched:
                self._disable()  # a fault input is active (or an encoder fault): refuse
            else:
                self.enabled = True
                self.command_nm = 0.0
                self.output_torque_nm = 0.0
                self.last_cmd_us = now_us
            self._send(self._status_report(frame.seq, now_us), out)
            return
        if isinstance(msg, Disable | Close):
            self._disable()
            self._clear_latches(encoder=False)
            if isinstance(msg, Close):
                self.streaming = False
            self._send(self._status_report(frame.seq, now_us), out)
            return
        if isinstance(msg, GetStatus):
            self._send(self._status_report(frame.seq, now_us), out)

    # --- the control tick ----------------------------------------------------------------
    def tick(
        self,
        now_us: int,
        encoder_counts: int,
        gauge_codes: tuple[int, ...] | list[int],
        inputs: int = 0,
    ) -> bytes:
        """One sampling instant: faults, watchdog, output, then the SAMPLE (when streaming)."""
        now_us &= 0xFFFFFFFF
        inputs = InputFlag(inputs & 0x0F)
        rising = inputs & ~self._inputs
        self._inputs = inputs
        faults: list[FaultCode] = []
        for flag, code, bit in _FAULT_INPUTS:
            if inputs & flag:
                self.latched |= bit
                if rising & flag:
                    self.fault_code = code
                    faults.append(code)
        if inputs & _DISABLING_INPUTS:
            self._disable()
        if self.enabled and elapsed_us(now_us, self.last_cmd_us) > WATCHDOG_US:
            self._disable()
            self.latched |= DeviceStatus.WATCHDOG_TRIPPED | DeviceStatus.DEVICE_FAULT
            self.fault_code = FaultCode.WATCHDOG
            self.watchdog_trips += 1
            faults.append(FaultCode.WATCHDOG)
        self.output_torque_nm = self.command_nm if self.enabled else 0.0
        out = bytearray()
        if not self.streaming:
            return b""
        status = self.status
        for code in faults:
            self._send(FaultReport(int(code), int(status), now_us), out)
        if inputs & InputFlag.ADC_CLIPPED:
            status |= DeviceStatus.ADC_CLIPPED
        errors = self.decoder.crc_errors + self.decoder.framing_errors
        if errors != self._errors_reported:
            status |= DeviceStatus.COMM_ERROR
            self._errors_reported = errors
        sample = Sample(
            t_us=now_us,
            encoder_counts=encoder_counts,
            status=int(status),
            cmd_seq=self.cmd_seq,
            torque_nm=self.output_torque_nm,
            gauge_codes=tuple(gauge_codes),
        )
        self._send(sample, out)
        return bytes(out)
