"""The FlexLink wire protocol (v1): framing, CRC, messages and an incremental decoder.

Pure functions and small dataclasses, no I/O. ``hw/PROTOCOL.md`` is the normative spec; the C
in ``hw/firmware/src/flexlink_proto.c`` implements the same bytes and both are checked against
``hw/firmware/vectors/flexlink_v1.txt`` (see ``hw.vectors``).

Frame (all multi-byte fields little-endian)::

    A5 5A | LEN | TYPE | SEQ lo SEQ hi | PAYLOAD (LEN bytes) | CRC lo CRC hi

CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, xorout 0; check value 0x29B1 for
b"123456789") over LEN, TYPE, SEQ and PAYLOAD. SEQ counts every frame a side sends.

Units on the wire: torque float32 [N m], time uint32 [µs] (wraps), encoder int32 [counts],
gauges int16 [ADC codes] scaled by ``DeviceCaps.gauge_volts_per_code`` [V/code].
"""

from __future__ import annotations

import binascii
import enum
import struct
from dataclasses import dataclass
from typing import ClassVar, Self

__all__ = [
    "PROTOCOL_VERSION",
    "SYNC",
    "HEADER_LEN",
    "CRC_LEN",
    "MAX_PAYLOAD",
    "MAX_FRAME",
    "WATCHDOG_US",
    "MAX_GAUGES",
    "MAX_RATES",
    "MAX_NAME",
    "MsgType",
    "FaultCode",
    "CapsFlag",
    "ProtocolError",
    "crc16",
    "length_ok",
    "encode_frame",
    "Frame",
    "Message",
    "Hello",
    "Enable",
    "Disable",
    "Command",
    "GetStatus",
    "Close",
    "DeviceCaps",
    "Sample",
    "StatusReport",
    "FaultReport",
    "encode",
    "parse",
    "Decoder",
    "f32",
    "f32_bits",
    "from_f32_bits",
]

PROTOCOL_VERSION = 1
SYNC = b"\xa5\x5a"
HEADER_LEN = 6  # sync(2) + len(1) + type(1) + seq(2)
CRC_LEN = 2
MAX_GAUGES = 8
MAX_RATES = 8
MAX_NAME = 31
MAX_PAYLOAD = 41 + 8 * MAX_GAUGES + MAX_NAME  # 136: the largest CAPABILITIES
MAX_FRAME = HEADER_LEN + MAX_PAYLOAD + CRC_LEN
WATCHDOG_US = 50_000  # [µs] device zeroes its output after this long without a valid command


class MsgType(enum.IntEnum):
    """Frame types. Host → device below 0x80, device → host from 0x80."""

    HELLO = 0x01
    ENABLE = 0x02
    DISABLE = 0x03
    COMMAND = 0x04
    GET_STATUS = 0x05
    CLOSE = 0x06
    CAPABILITIES = 0x81
    SAMPLE = 0x82
    STATUS = 0x83
    FAULT = 0x84


class FaultCode(enum.IntEnum):
    """Why the device latched a fault (FAULT frame, STATUS.fault_code)."""

    NONE = 0
    WATCHDOG = 1  # no valid command for WATCHDOG_US while enabled
    ESTOP = 2  # emergency-stop input active
    AMP_FAULT = 3  # amplifier fault input active
    ENCODER = 4  # impossible quadrature transition


class CapsFlag(enum.IntFlag):
    NONE = 0
    EMULATED = 1 << 0  # the device is an emulator, not hardware


class ProtocolError(ValueError):
    """A payload that passed the CRC but does not parse (wrong length or field value)."""


def crc16(data: bytes | bytearray | memoryview, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE of ``data`` (continue a running CRC by passing it as ``crc``)."""
    return binascii.crc_hqx(data, crc)


# Valid payload lengths per type: a header with any other (TYPE, LEN) is a framing error, so a
# corrupted length byte is caught before the decoder waits for a long bogus frame.
_CAPS_FIXED = 41  # fixed part of CAPABILITIES; + 8 per gauge + name length


def length_ok(msg_type: int, length: int) -> bool:
    """True when ``length`` is a valid payload length for ``msg_type``."""
    if msg_type in (MsgType.ENABLE, MsgType.DISABLE, MsgType.GET_STATUS, MsgType.CLOSE):
        return length == 0
    if msg_type in (MsgType.HELLO, MsgType.COMMAND):
        return length == 4
    if msg_type == MsgType.SAMPLE:
        return 18 <= length <= 16 + 2 * MAX_GAUGES and length % 2 == 0
    if msg_type == MsgType.STATUS:
        return length == 16
    if msg_type == MsgType.FAULT:
        return length == 8
    if msg_type == MsgType.CAPABILITIES:
        return _CAPS_FIXED + 8 <= length <= _CAPS_FIXED + 8 * MAX_GAUGES + MAX_NAME
    return False


_HEADER = struct.Struct("<2sBBH")


def encode_frame(msg_type: int, seq: int, payload: bytes = b"") -> bytes:
    """One complete frame: sync, header, payload and CRC."""
    if not length_ok(msg_type, len(payload)):
        raise ProtocolError(f"payload length {len(payload)} is not valid for type 0x{msg_type:02x}")
    head = _HEADER.pack(SYNC, len(payload), msg_type, seq & 0xFFFF)
    body = head[2:] + payload
    return SYNC + body + struct.pack("<H", crc16(body))


# --- float32 helpers ---------------------------------------------------------------------
_F32 = struct.Struct("<f")
_U32 = struct.Struct("<I")


def f32(x: float) -> float:
    """``x`` rounded to the nearest float32 (what travels on the wire)."""
    return _F32.unpack(_F32.pack(x))[0]


def f32_bits(x: float) -> int:
    """IEEE-754 binary32 bit pattern of ``x``."""
    return _U32.unpack(_F32.pack(x))[0]


def from_f32_bits(bits: int) -> float:
    return _F32.unpack(_U32.pack(bits & 0xFFFFFFFF))[0]


# --- messages ----------------------------------------------------------------------------
class Message:
    """Base of the payload dataclasses: ``TYPE``, ``pack() -> bytes``, ``unpack(bytes)``."""

    TYPE: ClassVar[MsgType]

    def pack(self) -> bytes:
        return b""

    @classmethod
    def unpack(cls, payload: bytes) -> Self:
        if payload:
            raise ProtocolError(f"{cls.__name__} has no payload, got {len(payload)} bytes")
        return cls()


def _check_len(name: str, payload: bytes, n: int) -> None:
    if len(payload) != n:
        raise ProtocolError(f"{name} payload must be {n} bytes, got {len(payload)}")


@dataclass(frozen=True, slots=True)
class Hello(Message):
    """Host → device: start a session at ``rate_hz`` (0: the device's default rate)."""

    TYPE: ClassVar[MsgType] = MsgType.HELLO
    _S: ClassVar[struct.Struct] = struct.Struct("<BBH")
    rate_hz: int = 0  # [Hz]
    version: int = PROTOCOL_VERSION
    flags: int = 0

    def pack(self) -> bytes:
        return self._S.pack(self.version, self.flags, self.rate_hz)

    @classmethod
    def unpack(cls, payload: bytes) -> Hello:
        _check_len("HELLO", payload, 4)
        version, flags, rate = cls._S.unpack(payload)
        return cls(rate_hz=rate, version=version, flags=flags)


@dataclass(frozen=True, slots=True)
class Enable(Message):
    """Host → device: enable the amplifier (torque 0 until the first COMMAND)."""

    TYPE: ClassVar[MsgType] = MsgType.ENABLE


@dataclass(frozen=True, slots=True)
class Disable(Message):
    """Host → device: output 0 now and disable the amplifier."""

    TYPE: ClassVar[MsgType] = MsgType.DISABLE


@dataclass(frozen=True, slots=True)
class GetStatus(Message):
    """Host → device: ask for a STATUS frame."""

    TYPE: ClassVar[MsgType] = MsgType.GET_STATUS


@dataclass(frozen=True, slots=True)
class Close(Message):
    """Host → device: disable, stop streaming, wait for the next HELLO."""

    TYPE: ClassVar[MsgType] = MsgType.CLOSE


@dataclass(frozen=True, slots=True)
class Command(Message):
    """Host → device: torque setpoint [N m]; applied on receipt, feeds the watchdog."""

    TYPE: ClassVar[MsgType] = MsgType.COMMAND
    torque_nm: float = 0.0

    def pack(self) -> bytes:
        return _F32.pack(self.torque_nm)

    @classmethod
    def unpack(cls, payload: bytes) -> Command:
        _check_len("COMMAND", payload, 4)
        return cls(torque_nm=_F32.unpack(payload)[0])


_SAMPLE_HEAD = struct.Struct("<IiHHf")
_GAUGE_STRUCTS = {n: struct.Struct(f"<{n}h") for n in range(1, MAX_GAUGES + 1)}


@dataclass(frozen=True, slots=True)
class Sample(Message):
    """Device → host, once per period while streaming."""

    TYPE: ClassVar[MsgType] = MsgType.SAMPLE
    t_us: int  # [µs] device clock at the sampling instant (uint32, wraps)
    encoder_counts: int  # [counts] int32
    status: int  # DeviceStatus bits (uint16)
    cmd_seq: int  # SEQ of the last valid COMMAND (uint16; 0 before any)
    torque_nm: float  # [N m] output the device applies from this instant
    gauge_codes: tuple[int, ...]  # [ADC codes] int16 per gauge

    def pack(self) -> bytes:
        n = len(self.gauge_codes)
        if not 1 <= n <= MAX_GAUGES:
            raise ProtocolError(f"SAMPLE needs 1..{MAX_GAUGES} gauges, got {n}")
        return _SAMPLE_HEAD.pack(
            self.t_us & 0xFFFFFFFF,
            self.encoder_counts,
            self.status & 0xFFFF,
            self.cmd_seq & 0xFFFF,
            self.torque_nm,
        ) + _GAUGE_STRUCTS[n].pack(*self.gauge_codes)

    @classmethod
    def unpack(cls, payload: bytes) -> Sample:
        n, odd = divmod(len(payload) - 16, 2)
        if odd or not 1 <= n <= MAX_GAUGES:
            raise ProtocolError(f"SAMPLE payload length {len(payload)} is invalid")
        t, counts, status, cmd_seq, torque = _SAMPLE_HEAD.unpack_from(payload)
        codes = _GAUGE_STRUCTS[n].unpack_from(payload, 16)
        return cls(t, counts, status, cmd_seq, torque, codes)


@dataclass(frozen=True, slots=True)
class StatusReport(Message):
    """Device → host: reply to HELLO-less requests (ENABLE, DISABLE, GET_STATUS, CLOSE)."""

    TYPE: ClassVar[MsgType] = MsgType.STATUS
    _S: ClassVar[struct.Struct] = struct.Struct("<HHIHHHBB")
    status: int  # DeviceStatus bits
    ack_seq: int  # SEQ of the host frame this answers
    t_us: int  # [µs] device clock
    rx_crc_errors: int = 0  # frames the device rejected for CRC (saturating uint16)
    rx_framing_errors: int = 0  # bad header (type/length) (saturating uint16)
    rx_lost: int = 0  # host frames missing by SEQ gaps (saturating uint16)
    watchdog_trips: int = 0  # since power-up (saturating uint8)
    fault_code: int = 0  # FaultCode of the last latched fault

    def pack(self) -> bytes:
        return self._S.pack(
            self.status,
            self.ack_seq & 0xFFFF,
            self.t_us & 0xFFFFFFFF,
            self.rx_crc_errors,
            self.rx_framing_errors,
            self.rx_lost,
            self.watchdog_trips,
            self.fault_code,
        )

    @classmethod
    def unpack(cls, payload: bytes) -> StatusReport:
        _check_len("STATUS", payload, 16)
        return cls(*cls._S.unpack(payload))


@dataclass(frozen=True, slots=True)
class FaultReport(Message):
    """Device → host, unsolicited, when a fault latches (before that tick's SAMPLE)."""

    TYPE: ClassVar[MsgType] = MsgType.FAULT
    _S: ClassVar[struct.Struct] = struct.Struct("<BBHI")
    code: int  # FaultCode
    status: int  # DeviceStatus bits after the fault
    t_us: int  # [µs] device clock

    def pack(self) -> bytes:
        return self._S.pack(self.code, 0, self.status, self.t_us & 0xFFFFFFFF)

    @classmethod
    def unpack(cls, payload: bytes) -> FaultReport:
        _check_len("FAULT", payload, 8)
        code, _reserved, status, t_us = cls._S.unpack(payload)
        return cls(code, status, t_us)


_CAPS_HEAD = struct.Struct("<BBHIffHBB8HI")
assert _CAPS_HEAD.size == _CAPS_FIXED - 1  # + name_len byte


@dataclass(frozen=True, slots=True)
class DeviceCaps(Message):
    """Device → host: reply to HELLO. Floats travel as float32."""

    TYPE: ClassVar[MsgType] = MsgType.CAPABILITIES
    rate_hz: int  # [Hz] the sample rate now in force
    encoder_counts_per_rev: int  # [counts/rev] after quadrature decoding
    torque_limit_nm: float  # [N m] the device clamps commands to ±this
    gauge_volts_per_code: float  # [V/code] gauge ADC scale
    rates_hz: tuple[int, ...]  # [Hz] rates the device accepts in HELLO (1..8)
    gauge_positions_m: tuple[float, ...]  # [m] from the clamp, one per gauge
    gauge_volts_per_strain: tuple[float, ...]  # [V per unit strain] bridge+amp calibration
    device_id: int = 0  # serial number
    name: str = ""  # ASCII, <= 31 chars (firmware/device name and version)
    watchdog_ms: int = WATCHDOG_US // 1000  # [ms]
    flags: int = 0  # CapsFlag
    protocol_version: int = PROTOCOL_VERSION

    @property
    def n_gauges(self) -> int:
        return len(self.gauge_positions_m)

    def pack(self) -> bytes:
        n = self.n_gauges
        if not 1 <= n <= MAX_GAUGES or len(self.gauge_volts_per_strain) != n:
            raise ProtocolError("CAPABILITIES needs 1..8 gauges with one calibration each")
        if not 1 <= len(self.rates_hz) <= MAX_RATES:
            raise ProtocolError(f"CAPABILITIES needs 1..{MAX_RATES} rates")
        name = self.name.encode("ascii")
        if len(name) > MAX_NAME:
            raise ProtocolError(f"device name longer than {MAX_NAME} bytes")
        rates = list(self.rates_hz) + [0] * (MAX_RATES - len(self.rates_hz))
        out = _CAPS_HEAD.pack(
            self.protocol_version,
            n,
            self.rate_hz,
            self.encoder_counts_per_rev,
            self.torque_limit_nm,
            self.gauge_volts_per_code,
            self.watchdog_ms,
            len(self.rates_hz),
            self.flags,
            *rates,
            self.device_id,
        )
        gauges = b"".join(
            struct.pack("<ff", r, v)
            for r, v in zip(self.gauge_positions_m, self.gauge_volts_per_strain, strict=True)
        )
        return out + gauges + bytes([len(name)]) + name

    @classmethod
    def unpack(cls, payload: bytes) -> DeviceCaps:
        if len(payload) < _CAPS_FIXED + 8:
            raise ProtocolError(f"CAPABILITIES payload too short ({len(payload)} bytes)")
        head = _CAPS_HEAD.unpack_from(payload)
        version, n, rate, cpr, limit, vpc, wd_ms, n_rates, flags = head[:9]
        rates = head[9:17]
        device_id = head[17]
        if not 1 <= n <= MAX_GAUGES or not 1 <= n_rates <= MAX_RATES:
            raise ProtocolError(f"CAPABILITIES with {n} gauges and {n_rates} rates is invalid")
        off = _CAPS_HEAD.size
        if off + 8 * n + 1 > len(payload):
            raise ProtocolError(f"CAPABILITIES too short for {n} gauges")
        pos, vps = [], []
        for _ in range(n):
            r, v = struct.unpack_from("<ff", payload, off)
            pos.append(r)
            vps.append(v)
            off += 8
        name_len = payload[off]
        if off + 1 + name_len != len(payload):
            raise ProtocolError("CAPABILITIES length does not match its gauge count and name")
        name = payload[off + 1 :].decode("ascii", errors="replace")
        return cls(
            rate_hz=rate,
            encoder_counts_per_rev=cpr,
            torque_limit_nm=limit,
            gauge_volts_per_code=vpc,
            rates_hz=tuple(rates[:n_rates]),
            gauge_positions_m=tuple(pos),
            gauge_volts_per_strain=tuple(vps),
            device_id=device_id,
            name=name,
            watchdog_ms=wd_ms,
            flags=flags,
            protocol_version=version,
        )


_BY_TYPE: dict[int, type[Message]] = {
    cls.TYPE: cls
    for cls in (
        Hello,
        Enable,
        Disable,
        Command,
        GetStatus,
        Close,
        DeviceCaps,
        Sample,
        StatusReport,
        FaultReport,
    )
}


def encode(msg: Message, seq: int) -> bytes:
    """The frame carrying ``msg`` with sequence number ``seq``."""
    return encode_frame(msg.TYPE, seq, msg.pack())


@dataclass(frozen=True, slots=True)
class Frame:
    """A frame that passed the header and CRC checks."""

    type: int
    seq: int
    payload: bytes

    def message(self) -> Message:
        return parse(self)


def parse(frame: Frame) -> Message:
    """The message in a frame; raises ProtocolError for an unknown type or bad payload."""
    cls = _BY_TYPE.get(frame.type)
    if cls is None:
        raise ProtocolError(f"unknown frame type 0x{frame.type:02x}")
    try:
        return cls.unpack(frame.payload)
    except struct.error as exc:
        raise ProtocolError(f"{cls.__name__}: {exc}") from exc


# --- the incremental decoder -------------------------------------------------------------
class Decoder:
    """Bytes in, valid frames out; resynchronises after garbage, counts what it rejects.

    Algorithm (identical in ``flexlink_proto.c``; the test vectors pin it down):
      1. Drop bytes up to the first ``A5 5A`` pair (a lone trailing ``A5`` is kept).
      2. With 6 header bytes, a (TYPE, LEN) pair that ``length_ok`` refuses is a framing error.
      3. With the whole frame, a CRC mismatch is a CRC error.
      On an error only the first sync byte is dropped and the scan restarts one byte further,
      so a valid frame hidden behind a false sync is still found.

    Counters: ``frames``, ``crc_errors``, ``framing_errors`` and ``bytes_skipped`` (every byte
    dropped outside a valid frame). Invariant:
    ``bytes_in == bytes_in_frames + bytes_skipped + pending``.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.frames = 0
        self.crc_errors = 0
        self.framing_errors = 0
        self.bytes_skipped = 0
        self.bytes_in = 0
        self.bytes_in_frames = 0

    @property
    def pending(self) -> int:
        """Bytes held while waiting for the rest of a frame."""
        return len(self._buf)

    def resync(self) -> None:
        """Forget buffered bytes without counting them (after a deliberate skip)."""
        self.bytes_in -= len(self._buf)
        self._buf.clear()

    def counters(self) -> dict[str, int]:
        return {
            "frames": self.frames,
            "crc_errors": self.crc_errors,
            "framing_errors": self.framing_errors,
            "bytes_skipped": self.bytes_skipped,
            "pending": self.pending,
        }

    def feed(self, data: bytes | bytearray | memoryview) -> list[Frame]:
        """Consume ``data``; return the frames completed by it, in order."""
        buf = self._buf
        buf += data
        self.bytes_in += len(data)
        out: list[Frame] = []
        pos = 0
        n = len(buf)
        while True:
            i = buf.find(SYNC, pos)
            if i < 0:
                # Keep a trailing lone A5: it may be the first half of the next sync.
                keep = 1 if n > pos and buf[n - 1] == 0xA5 else 0
                self.bytes_skipped += n - pos - keep
                pos = n - keep
                break
            self.bytes_skipped += i - pos
            pos = i
            if n - pos < HEADER_LEN:
                break
            length = buf[pos + 2]
            msg_type = buf[pos + 3]
            if not length_ok(msg_type, length):
                self.framing_errors += 1
                self.bytes_skipped += 1
                pos += 1
                continue
            end = pos + HEADER_LEN + length + CRC_LEN
            if n < end:
                break
            body = memoryview(buf)[pos + 2 : end - CRC_LEN]
            crc = buf[end - 2] | (buf[end - 1] << 8)
            if crc16(body) != crc:
                body.release()
                self.crc_errors += 1
                self.bytes_skipped += 1
                pos += 1
                continue
            body.release()
            seq = buf[pos + 4] | (buf[pos + 5] << 8)
            out.append(Frame(msg_type, seq, bytes(buf[pos + HEADER_LEN : end - CRC_LEN])))
            self.frames += 1
            self.bytes_in_frames += end - pos
            pos = end
        if pos:
            del buf[:pos]
        return out
