"""Protocol test vectors shared by the Python driver and the C firmware core.

``generate()`` writes, from ``hw.protocol`` and ``hw.device``, a line-oriented text file that
the host harness ``hw/firmware/host/vector_test.c`` (built with gcc) replays against
``flexlink_proto.c`` / ``flexlink_device.c``; ``check()`` replays it against the Python code.
Both must agree byte for byte: CRCs, every message type packed and parsed, rejected payloads,
decoder streams (garbage, corruption, false syncs, truncation) with their error counters, and
device sessions (handshake, enable, watchdog at exactly 50 ms, clamping, NaN, faults, clock
wrap) with every byte the device transmits and its output torque after each event.

Format: one record per line, ``kind key=value ...``; integers decimal or 0x-hex; byte strings
hex (``-`` when empty); float32 values as their bit patterns in hex; lists comma-separated.

    python -m hw.vectors write   # regenerate hw/firmware/vectors/flexlink_v1.txt
    python -m hw.vectors check   # replay the file against the Python implementation
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path

from .device import DeviceConfig, DeviceCore, InputFlag
from .protocol import (
    SYNC,
    Close,
    Command,
    Decoder,
    DeviceCaps,
    Disable,
    Enable,
    FaultReport,
    Frame,
    GetStatus,
    Hello,
    Message,
    MsgType,
    ProtocolError,
    Sample,
    StatusReport,
    crc16,
    encode,
    encode_frame,
    f32,
    f32_bits,
    from_f32_bits,
    parse,
)

__all__ = ["VECTOR_FILE", "generate", "check", "main"]

VECTOR_FILE = Path(__file__).resolve().parent / "firmware" / "vectors" / "flexlink_v1.txt"


# --- deterministic pseudo-random bytes (xorshift32: the same in any Python version) -------
class _XorShift:
    def __init__(self, seed: int) -> None:
        self.x = seed & 0xFFFFFFFF or 1

    def next(self) -> int:
        x = self.x
        x ^= (x << 13) & 0xFFFFFFFF
        x ^= x >> 17
        x ^= (x << 5) & 0xFFFFFFFF
        self.x = x
        return x

    def bytes(self, n: int) -> bytes:
        return bytes(self.next() & 0xFF for _ in range(n))

    def below(self, n: int) -> int:
        return self.next() % n


def _hex(b: bytes) -> str:
    return b.hex() if b else "-"


def _unhex(s: str) -> bytes:
    return b"" if s == "-" else bytes.fromhex(s)


def _ints(s: str) -> list[int]:
    return [] if s == "-" else [int(v, 0) for v in s.split(",")]


def _bits_list(values: tuple[float, ...] | list[float]) -> str:
    return ",".join(f"0x{f32_bits(v):08x}" for v in values)


def _floats(s: str) -> tuple[float, ...]:
    return tuple(from_f32_bits(b) for b in _ints(s))


# --- the records ---------------------------------------------------------------------------
def _msg_record(msg: Message, seq: int) -> str:
    frame = encode(msg, seq)
    if isinstance(msg, Hello):
        fields = f"version={msg.version} flags={msg.flags} rate_hz={msg.rate_hz}"
        kind = "hello"
    elif isinstance(msg, Command):
        fields = f"torque=0x{f32_bits(msg.torque_nm):08x}"
        kind = "command"
    elif isinstance(msg, Sample):
        fields = (
            f"t_us={msg.t_us} counts={msg.encoder_counts} status={msg.status} "
            f"cmd_seq={msg.cmd_seq} torque=0x{f32_bits(msg.torque_nm):08x} "
            f"gauges={','.join(str(g) for g in msg.gauge_codes)}"
        )
        kind = "sample"
    elif isinstance(msg, StatusReport):
        fields = (
            f"status={msg.status} ack_seq={msg.ack_seq} t_us={msg.t_us} "
            f"rx_crc={msg.rx_crc_errors} rx_framing={msg.rx_framing_errors} "
            f"rx_lost={msg.rx_lost} wd_trips={msg.watchdog_trips} fault={msg.fault_code}"
        )
        kind = "status"
    elif isinstance(msg, FaultReport):
        fields = f"code={msg.code} status={msg.status} t_us={msg.t_us}"
        kind = "fault"
    elif isinstance(msg, DeviceCaps):
        fields = (
            f"version={msg.protocol_version} rate_hz={msg.rate_hz} "
            f"cpr={msg.encoder_counts_per_rev} "
            f"torque_limit=0x{f32_bits(msg.torque_limit_nm):08x} "
            f"vpc=0x{f32_bits(msg.gauge_volts_per_code):08x} watchdog_ms={msg.watchdog_ms} "
            f"flags={msg.flags} rates={','.join(str(r) for r in msg.rates_hz)} "
            f"device_id={msg.device_id} pos={_bits_list(msg.gauge_positions_m)} "
            f"vps={_bits_list(msg.gauge_volts_per_strain)} "
            f"name={_hex(msg.name.encode('ascii'))}"
        )
        kind = "caps"
    else:
        return f"empty type=0x{msg.TYPE:02x} seq={seq} bytes={frame.hex()}"
    return f"{kind} seq={seq} {fields} bytes={frame.hex()}"


def _messages() -> Iterator[tuple[Message, int]]:
    yield Hello(rate_hz=1000), 0
    yield Hello(rate_hz=0, version=1, flags=0), 1
    yield Hello(rate_hz=65535, version=255, flags=7), 0xFFFF
    for bits in (0x00000000, 0x80000000, 0x3F800000, 0xC0A00000, 0x7F800000, 0x7FC00000,
                 0x00000001, 0x3DCCCCCD):  # fmt: skip
        yield Command(torque_nm=from_f32_bits(bits)), 0x1234 + bits % 7
    yield Sample(0, 0, 0, 0, 0.0, (0, 0, 0)), 0
    yield Sample(1000, -5, 1, 7, 1.5, (1, -2, 3)), 9
    yield Sample(0xFFFFFFFF, -(2**31), 0xFFFF, 0xFFFF, -5.0, (-32768, 32767, -1)), 0xFFFF
    yield Sample(123456789, 2**31 - 1, 0x41, 42, f32(0.1), (511,)), 300
    yield Sample(77, 4096, 0x25, 3, f32(-2.25), tuple(range(-4, 4))), 1
    yield StatusReport(1, 5, 123456, 0, 0, 0, 0, 0), 2
    yield StatusReport(0x42, 0xFFFF, 0xFFFFFFFF, 0xFFFF, 3, 17, 255, 1), 4000
    yield FaultReport(1, 0x42, 51000), 77
    yield FaultReport(4, 0x08, 0), 0
    yield _mega_config().caps(1000), 0
    yield (
        DeviceCaps(
            rate_hz=10000,
            encoder_counts_per_rev=2**32 - 1,
            torque_limit_nm=f32(0.5),
            gauge_volts_per_code=f32(20.0 / 65536),
            rates_hz=(250, 500, 1000, 2000, 4000, 5000, 8000, 10000),
            gauge_positions_m=(f32(0.25),),
            gauge_volts_per_strain=(f32(1312.5),),
            device_id=0xDEADBEEF,
            name="",
            flags=1,
        ),
        513,
    )
    yield (
        DeviceCaps(
            rate_hz=500,
            encoder_counts_per_rev=4096,
            torque_limit_nm=5.0,
            gauge_volts_per_code=f32(5.0 / 1024),
            rates_hz=(500,),
            gauge_positions_m=tuple(f32(0.1 * k) for k in range(8)),
            gauge_volts_per_strain=tuple(f32(1000.0 + k) for k in range(8)),
            device_id=1,
            name="x" * 31,
        ),
        2,
    )
    for cls in (Enable, Disable, GetStatus, Close):
        yield cls(), 0x0102


def _bad_payloads() -> Iterator[tuple[int, bytes]]:
    caps = _mega_config().caps(1000).pack()
    yield MsgType.CAPABILITIES, caps[:-1]  # name length disagrees with LEN
    yield MsgType.CAPABILITIES, caps + b"!"  # one byte too many
    yield MsgType.CAPABILITIES, caps[:1] + b"\x00" + caps[2:]  # zero gauges
    yield MsgType.CAPABILITIES, caps[:1] + b"\x09" + caps[2:]  # nine gauges
    yield MsgType.CAPABILITIES, caps[:18] + b"\x00" + caps[19:]  # zero rates
    yield MsgType.CAPABILITIES, caps[:1] + b"\x08" + caps[2:49]  # too short for 8 gauges


def _decode_streams() -> Iterator[tuple[str, bytes]]:
    s1 = encode(Sample(1000, 12, 1, 3, 0.5, (10, -20, 30)), 5)
    s2 = encode(Sample(2000, 13, 1, 4, 0.25, (11, -21, 31)), 6)
    st = encode(StatusReport(1, 2, 300, 0, 0, 0, 0, 0), 7)
    caps = encode(_mega_config().caps(500), 8)
    yield "empty", b""
    yield "two_frames", s1 + s2
    yield "garbage_then_frame", b"\x00\xff\x13\xa5\x11" + s1
    bad_crc = bytearray(s1)
    bad_crc[-1] ^= 0x40
    yield "bad_crc_then_frame", bytes(bad_crc) + s2
    bad_payload = bytearray(s1)
    bad_payload[10] ^= 0x01
    yield "bit_flip_then_frame", bytes(bad_payload) + s2
    yield "false_sync_bad_length", SYNC + b"\x03\x82\x00" + s1
    yield "false_sync_unknown_type", SYNC + b"\x00\x7f" + s2
    # A plausible SAMPLE header whose length swallows the start of the real frame: the CRC
    # fails, one byte is dropped, the rescan finds the real frame inside the buffer.
    yield "false_header_swallows_frame", SYNC + b"\x16\x82\x01\x00" + s1 + s2
    yield "double_sync_byte", b"\xa5" + s1
    yield "truncated_tail", s1 + s2[:9]
    yield "lone_sync_tail", s1 + b"\xa5"
    yield "sync_pair_tail", s1 + SYNC
    yield "oversize_caps_length", SYNC + b"\xff\x81" + st
    yield (
        "every_type",
        b"".join(encode(m, k) for k, (m, _) in enumerate(_messages()) if not isinstance(m, Command))
        + caps,
    )
    rng = _XorShift(0xF1E2D3C4)
    frames = [s1, s2, st, caps, encode(Command(1.0), 9), encode(Enable(), 10)]
    for trial in range(4):
        out = bytearray()
        for _ in range(6):
            out += rng.bytes(rng.below(40))
            f = bytearray(frames[rng.below(len(frames))])
            if rng.below(3) == 0:
                f[2 + rng.below(len(f) - 2)] ^= 1 << rng.below(8)
            out += f
        yield f"random_{trial}", bytes(out)
    yield "random_noise", _XorShift(12345).bytes(512)


def _decode_record(name: str, stream: bytes) -> str:
    d = Decoder()
    got = d.feed(stream)
    c = d.counters()
    got_s = ",".join(f"{f.type:02x}:{f.seq}:{_hex(f.payload)}" for f in got) or "-"
    return (
        f"decode name={name} stream={_hex(stream)} frames={len(got)} "
        f"crc_errors={c['crc_errors']} framing_errors={c['framing_errors']} "
        f"bytes_skipped={c['bytes_skipped']} pending={c['pending']} got={got_s}"
    )


# --- device sessions -----------------------------------------------------------------------
def _mega_config() -> DeviceConfig:
    """The reference firmware's constants (hw/firmware/flexlink_mega/flexlink_mega.ino)."""
    return DeviceConfig(
        gauge_positions_m=(f32(0.094436), f32(0.355912), f32(0.641662)),
        gauge_volts_per_strain=(f32(1312.5),) * 3,
        gauge_volts_per_code=f32(5.0 / 1024),
        encoder_counts_per_rev=4096,
        torque_limit_nm=5.0,
        rates_hz=(250, 500, 1000, 2000),
        default_rate_hz=1000,
        device_id=1,
        name="flexlink-mega v1",
        flags=0,
    )


def _device_record(c: DeviceConfig) -> str:
    return (
        f"device n_gauges={c.n_gauges} pos={_bits_list(c.gauge_positions_m)} "
        f"vps={_bits_list(c.gauge_volts_per_strain)} "
        f"vpc=0x{f32_bits(c.gauge_volts_per_code):08x} cpr={c.encoder_counts_per_rev} "
        f"torque_limit=0x{f32_bits(c.torque_limit_nm):08x} "
        f"rates={','.join(str(r) for r in c.rates_hz)} default_rate={c.default_rate_hz} "
        f"device_id={c.device_id} name={_hex(c.name.encode('ascii'))} flags={c.flags}"
    )


def _state_record(core: DeviceCore) -> str:
    return (
        f"state output=0x{f32_bits(core.output_torque_nm):08x} enabled={int(core.enabled)} "
        f"streaming={int(core.streaming)} status={int(core.status)} rate_hz={core.rate_hz} "
        f"fault={int(core.fault_code)} cmd_seq={core.cmd_seq}"
    )


class _Host:
    """Builds host frames with a running sequence number."""

    def __init__(self) -> None:
        self.seq = 0

    def __call__(self, msg: Message) -> bytes:
        frame = encode(msg, self.seq)
        self.seq = (self.seq + 1) & 0xFFFF
        return frame


Step = tuple  # ("rx", t_us, data) | ("tick", t_us, counts, codes, inputs)


def _sessions() -> Iterator[tuple[str, list[Step]]]:
    g = (100, -200, 300)
    h = _Host()
    yield (
        "handshake",
        [
            ("tick", 500, 0, g, 0),  # not streaming yet: nothing sent
            ("rx", 900, h(Hello(rate_hz=500))),
            ("tick", 1000, 10, g, 0),
            ("rx", 1100, h(GetStatus())),
            ("tick", 3000, 11, g, 0),
            ("rx", 3100, h(Hello(rate_hz=333))),  # unsupported: keeps 500 Hz
            ("rx", 3200, h(Hello(rate_hz=0))),  # default rate
            ("tick", 4000, 12, g, 0),
        ],
    )
    h = _Host()
    steps: list[Step] = [
        ("rx", 0, h(Hello(rate_hz=1000))),
        ("rx", 100, h(Command(1.0))),  # not enabled: ignored
        ("tick", 1000, 0, g, 0),
        ("rx", 1500, h(Enable())),
        ("tick", 2000, 0, g, 0),
        ("rx", 2000, h(Command(1.25))),
    ]
    for k in range(3, 53):
        steps.append(("tick", k * 1000, k, g, 0))  # no command since t=2000 µs
    steps += [
        ("tick", 53000, 53, g, 0),  # 51 ms since the last command: trips
        ("tick", 54000, 54, g, 0),
        ("rx", 54100, h(Command(2.0))),  # disabled after the trip: ignored
        ("rx", 54200, h(Enable())),  # clears the latch
        ("rx", 54300, h(Command(-0.5))),
        ("tick", 55000, 55, g, 0),
    ]
    yield "watchdog", steps
    h = _Host()
    yield (
        "clamp_nan_disable",
        [
            ("rx", 0, h(Hello(rate_hz=2000))),
            ("rx", 10, h(Enable())),
            ("rx", 20, h(Command(7.5))),  # clamped to +5
            ("tick", 500, 1, g, 0),
            ("rx", 600, h(Command(-1e30))),  # clamped to -5
            ("tick", 1000, 2, g, 0),
            ("rx", 1100, h(Command(float("nan")))),  # not valid: ignored, no watchdog feed
            ("rx", 1200, h(Command(float("inf")))),
            ("tick", 1500, 3, g, 0),
            ("rx", 1600, h(Command(0.75))),
            ("rx", 1700, h(Disable())),  # immediate zero
            ("tick", 2000, 4, g, 0),
            ("rx", 2100, h(Close())),  # stops streaming
            ("tick", 2500, 5, g, 0),
        ],
    )
    h = _Host()
    yield (
        "estop_and_amp_fault",
        [
            ("rx", 0, h(Hello(rate_hz=1000))),
            ("rx", 10, h(Enable())),
            ("rx", 20, h(Command(0.5))),
            ("tick", 1000, 1, g, int(InputFlag.ESTOP)),  # FAULT(ESTOP), disabled
            ("tick", 2000, 2, g, int(InputFlag.ESTOP)),  # held: no second FAULT
            ("rx", 2100, h(Enable())),  # refused while held
            ("tick", 3000, 3, g, 0),  # released
            ("rx", 3100, h(Enable())),  # accepted
            ("rx", 3200, h(Command(0.5))),
            ("tick", 4000, 4, g, int(InputFlag.AMP_FAULT | InputFlag.ADC_CLIPPED)),
            ("tick", 5000, 5, g, int(InputFlag.ADC_CLIPPED)),
            ("rx", 5100, h(Disable())),
            ("tick", 6000, 6, g, 0),
        ],
    )
    h = _Host()
    yield (
        "encoder_fault",
        [
            ("rx", 0, h(Hello(rate_hz=1000))),
            ("rx", 10, h(Enable())),
            ("tick", 1000, 1, g, int(InputFlag.ENCODER_ERROR)),
            ("rx", 1100, h(Enable())),  # refused: an encoder fault needs a new session
            ("tick", 2000, 2, g, 0),
            ("rx", 2100, h(Hello(rate_hz=1000))),
            ("rx", 2200, h(Enable())),
            ("tick", 3000, 3, g, 0),
        ],
    )
    h = _Host()
    hello = h(Hello(rate_hz=1000))
    enable = h(Enable())
    cmd = bytearray(h(Command(0.5)))
    cmd[7] ^= 0x10  # corrupted on the wire: CRC error at the device
    h.seq += 3  # three host frames lost
    yield (
        "rx_errors",
        [
            ("rx", 0, hello),
            ("rx", 10, enable[:5]),  # split across two reads
            ("rx", 20, enable[5:]),
            ("rx", 30, bytes(cmd)),
            ("tick", 1000, 1, g, 0),  # COMM_ERROR once
            ("rx", 1100, b"\x00\x01\x02" + h(Command(0.25))),
            ("tick", 2000, 2, g, 0),
            ("rx", 2100, h(GetStatus())),
            ("tick", 3000, 3, g, 0),
        ],
    )
    h = _Host()
    t0 = 0xFFFFFFFF - 20_000
    wrap: list[Step] = [
        ("rx", t0, h(Hello(rate_hz=250))),
        ("rx", t0 + 10, h(Enable())),
        ("rx", t0 + 20, h(Command(0.1))),
    ]
    for k in range(1, 20):
        wrap.append(("tick", (t0 + 4000 * k) & 0xFFFFFFFF, k, g, 0))
    yield "clock_wrap", wrap


def _session_records(name: str, steps: list[Step], config: DeviceConfig) -> Iterator[str]:
    core = DeviceCore(config)
    yield f"session name={name}"
    for step in steps:
        if step[0] == "rx":
            _, t_us, data = step
            out = core.receive(data, t_us)
            yield f"rx t_us={t_us} data={_hex(data)}"
        else:
            _, t_us, counts, codes, inputs = step
            out = core.tick(t_us, counts, codes, inputs)
            yield (
                f"tick t_us={t_us} counts={counts} gauges={','.join(str(c) for c in codes)} "
                f"inputs={inputs}"
            )
        yield f"expect data={_hex(out)}"
        yield _state_record(core)
    yield "end"


def generate() -> str:
    """The vector file's text, from the Python implementation."""
    lines = [
        "# FlexLink protocol v1 test vectors. Generated by `python -m hw.vectors write`",
        "# from hw/protocol.py and hw/device.py; replayed by hw/firmware/host/vector_test.c",
        "# and hw.vectors.check(). Do not edit by hand. Format: see hw/vectors.py.",
    ]
    for data in (b"123456789", b"", b"\x00", b"\xff", SYNC, _XorShift(7).bytes(64)):
        lines.append(f"crc data={_hex(data)} crc=0x{crc16(data):04x}")
    for msg_type, seq, payload in (
        (MsgType.ENABLE, 0, b""),
        (MsgType.COMMAND, 0xFFFF, b"\x00\x00\x80\x3f"),
        (MsgType.SAMPLE, 258, bytes(range(22))),
        (MsgType.FAULT, 9, b"\xa5\x5a\xa5\x5a\x00\x00\x00\x00"),
    ):
        frame = encode_frame(msg_type, seq, payload)
        lines.append(
            f"frame type=0x{msg_type:02x} seq={seq} payload={_hex(payload)} bytes={frame.hex()}"
        )
    lines += [_msg_record(m, seq) for m, seq in _messages()]
    lines += [f"bad type=0x{t:02x} payload={_hex(p)}" for t, p in _bad_payloads()]
    lines += [_decode_record(name, stream) for name, stream in _decode_streams()]
    config = _mega_config()
    lines.append(_device_record(config))
    for name, steps in _sessions():
        lines += list(_session_records(name, steps, config))
    return "\n".join(lines) + "\n"


# --- replay against the Python implementation --------------------------------------------
def _fields(tokens: list[str]) -> dict[str, str]:
    out = {}
    for tok in tokens:
        key, _, value = tok.partition("=")
        out[key] = value
    return out


def _same_message(a: Message, b: Message) -> bool:
    """Equality that compares float32 fields by bit pattern (NaN == NaN here)."""
    return encode(a, 0) == encode(b, 0)


def _message_from(kind: str, f: dict[str, str]) -> Message:
    if kind == "hello":
        return Hello(
            rate_hz=int(f["rate_hz"], 0), version=int(f["version"], 0), flags=int(f["flags"], 0)
        )
    if kind == "command":
        return Command(from_f32_bits(int(f["torque"], 0)))
    if kind == "sample":
        return Sample(
            int(f["t_us"], 0),
            int(f["counts"], 0),
            int(f["status"], 0),
            int(f["cmd_seq"], 0),
            from_f32_bits(int(f["torque"], 0)),
            tuple(_ints(f["gauges"])),
        )
    if kind == "status":
        return StatusReport(
            *(
                int(f[k], 0)
                for k in (
                    "status",
                    "ack_seq",
                    "t_us",
                    "rx_crc",
                    "rx_framing",
                    "rx_lost",
                    "wd_trips",
                    "fault",
                )
            )
        )
    if kind == "fault":
        return FaultReport(int(f["code"], 0), int(f["status"], 0), int(f["t_us"], 0))
    if kind == "caps":
        return DeviceCaps(
            rate_hz=int(f["rate_hz"], 0),
            encoder_counts_per_rev=int(f["cpr"], 0),
            torque_limit_nm=from_f32_bits(int(f["torque_limit"], 0)),
            gauge_volts_per_code=from_f32_bits(int(f["vpc"], 0)),
            rates_hz=tuple(_ints(f["rates"])),
            gauge_positions_m=_floats(f["pos"]),
            gauge_volts_per_strain=_floats(f["vps"]),
            device_id=int(f["device_id"], 0),
            name=_unhex(f["name"]).decode("ascii"),
            watchdog_ms=int(f["watchdog_ms"], 0),
            flags=int(f["flags"], 0),
            protocol_version=int(f["version"], 0),
        )
    raise ValueError(f"unknown message record {kind!r}")


_EMPTY = {int(c.TYPE): c for c in (Enable, Disable, GetStatus, Close)}


def _config_from(f: dict[str, str]) -> DeviceConfig:
    return DeviceConfig(
        gauge_positions_m=_floats(f["pos"]),
        gauge_volts_per_strain=_floats(f["vps"]),
        gauge_volts_per_code=from_f32_bits(int(f["vpc"], 0)),
        encoder_counts_per_rev=int(f["cpr"], 0),
        torque_limit_nm=from_f32_bits(int(f["torque_limit"], 0)),
        rates_hz=tuple(_ints(f["rates"])),
        default_rate_hz=int(f["default_rate"], 0),
        device_id=int(f["device_id"], 0),
        name=_unhex(f["name"]).decode("ascii"),
        flags=int(f["flags"], 0),
    )


def check(text: str) -> int:
    """Replay every record against the Python implementation; returns the number of checks.

    Raises ``AssertionError`` naming the line of the first mismatch.
    """
    n = 0
    config: DeviceConfig | None = None
    core: DeviceCore | None = None
    last_out = b""
    for lineno, line in enumerate(text.splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        kind, *tokens = line.split()
        f = _fields(tokens)

        def fail(what: str, _lineno: int = lineno, _kind: str = kind) -> AssertionError:
            return AssertionError(f"vector line {_lineno} ({_kind}): {what}")

        if kind == "crc":
            if crc16(_unhex(f["data"])) != int(f["crc"], 0):
                raise fail("CRC differs")
        elif kind == "frame":
            t, seq, payload = int(f["type"], 0), int(f["seq"], 0), _unhex(f["payload"])
            if encode_frame(t, seq, payload) != _unhex(f["bytes"]):
                raise fail("encoded frame differs")
            if Decoder().feed(_unhex(f["bytes"])) != [Frame(t, seq, payload)]:
                raise fail("decoded frame differs")
        elif kind in ("hello", "command", "sample", "status", "fault", "caps", "empty"):
            seq = int(f["seq"], 0)
            frame_bytes = _unhex(f["bytes"])
            msg = _EMPTY[int(f["type"], 0)]() if kind == "empty" else _message_from(kind, f)
            if encode(msg, seq) != frame_bytes:
                raise fail("packed bytes differ")
            frames = Decoder().feed(frame_bytes)
            if len(frames) != 1 or frames[0].seq != seq:
                raise fail("frame does not decode")
            if not _same_message(parse(frames[0]), msg):
                raise fail("parsed fields differ")
        elif kind == "bad":
            try:
                parse(Frame(int(f["type"], 0), 0, _unhex(f["payload"])))
            except ProtocolError:
                pass
            else:
                raise fail("a bad payload was accepted")
        elif kind == "decode":
            stream = _unhex(f["stream"])
            for chunked in (False, True):
                d = Decoder()
                got = (
                    [fr for b in stream for fr in d.feed(bytes([b]))] if chunked else d.feed(stream)
                )
                got_s = ",".join(f"{g.type:02x}:{g.seq}:{_hex(g.payload)}" for g in got) or "-"
                c = d.counters()
                if got_s != f["got"] or len(got) != int(f["frames"]):
                    raise fail(f"frames differ (bytewise={chunked})")
                for key in ("crc_errors", "framing_errors", "bytes_skipped", "pending"):
                    if c[key] != int(f[key]):
                        raise fail(f"{key} {c[key]} != {f[key]} (bytewise={chunked})")
        elif kind == "device":
            config = _config_from(f)
        elif kind == "session":
            if config is None:
                raise fail("session before any device record")
            core = DeviceCore(config)
        elif kind == "rx":
            assert core is not None
            last_out = core.receive(_unhex(f["data"]), int(f["t_us"], 0))
        elif kind == "tick":
            assert core is not None
            last_out = core.tick(
                int(f["t_us"], 0), int(f["counts"], 0), _ints(f["gauges"]), int(f["inputs"], 0)
            )
        elif kind == "expect":
            if last_out != _unhex(f["data"]):
                raise fail(f"device sent {_hex(last_out)}")
        elif kind == "state":
            assert core is not None
            got = _state_record(core)
            if got != line:
                raise fail(f"device state is {got!r}")
        elif kind == "end":
            core = None
            continue
        else:
            raise fail("unknown record")
        n += 1
    return n


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    cmd = args[0] if args else "check"
    if cmd == "write":
        VECTOR_FILE.parent.mkdir(parents=True, exist_ok=True)
        VECTOR_FILE.write_text(generate())
        print(f"wrote {VECTOR_FILE} ({check(VECTOR_FILE.read_text())} checks)")
        return 0
    if cmd == "check":
        text = VECTOR_FILE.read_text()
        if text != generate():
            print("vector file is out of date: run `python -m hw.vectors write`")
            return 1
        print(f"{check(text)} checks passed")
        return 0
    print("usage: python -m hw.vectors [write|check]")
    return 2


if __name__ == "__main__":
    sys.exit(main())
