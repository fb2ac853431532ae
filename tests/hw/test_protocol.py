"""The wire protocol: CRC parameters, frame layout, messages, and the resynchronising decoder."""

from __future__ import annotations

import math
import random
import struct

import pytest

from hw import vectors
from hw.protocol import (
    MAX_FRAME,
    SYNC,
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
    length_ok,
    parse,
)


def reference_crc(data: bytes) -> int:
    """CRC-16/CCITT-FALSE straight from its definition (poly 0x1021, init 0xFFFF, MSB first)."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else crc << 1
            crc &= 0xFFFF
    return crc


def test_crc_is_ccitt_false_with_its_catalogue_check_value() -> None:
    assert crc16(b"123456789") == 0x29B1  # the CRC catalogue's check value
    rng = random.Random(1)
    for n in (0, 1, 2, 7, 64, 300):
        data = rng.randbytes(n)
        assert crc16(data) == reference_crc(data)


def test_frame_layout_byte_by_byte() -> None:
    payload = bytes(range(4))
    frame = encode_frame(MsgType.COMMAND, 0x1234, payload)
    assert frame[:2] == SYNC
    assert frame[2] == 4 and frame[3] == 0x04  # LEN, TYPE
    assert frame[4:6] == b"\x34\x12"  # SEQ little-endian
    assert frame[6:10] == payload
    assert frame[10:] == struct.pack("<H", reference_crc(frame[2:10]))
    assert len(frame) == 6 + 4 + 2


MESSAGES: list[tuple[Message, int]] = [
    (Hello(rate_hz=500), 0),
    (Enable(), 1),
    (Disable(), 2),
    (GetStatus(), 3),
    (Command(-1.5), 0xFFFF),
    (Sample(2**32 - 1, -(2**31), 0xFFFF, 7, 4.75, (-32768, 0, 32767)), 5),
    (Sample(1, 2, 3, 4, 0.5, tuple(range(8))), 6),
    (StatusReport(0x41, 9, 123, 1, 2, 3, 4, 1), 7),
    (FaultReport(1, 0x42, 99), 8),
    (
        DeviceCaps(
            rate_hz=1000,
            encoder_counts_per_rev=4096,
            torque_limit_nm=5.0,
            gauge_volts_per_code=f32(20 / 65536),
            rates_hz=(500, 1000),
            gauge_positions_m=(f32(0.1), f32(0.35), f32(0.65)),
            gauge_volts_per_strain=(1312.5, 1312.5, 1312.5),
            device_id=42,
            name="flexlink test",
            flags=1,
        ),
        9,
    ),
]


@pytest.mark.parametrize(("msg", "seq"), MESSAGES, ids=lambda v: type(v).__name__)
def test_every_message_survives_the_wire(msg: Message, seq: int) -> None:
    frames = Decoder().feed(encode(msg, seq))
    assert len(frames) == 1 and frames[0].seq == seq and frames[0].type == msg.TYPE
    assert parse(frames[0]) == msg


def test_lengths_are_checked_per_type() -> None:
    assert length_ok(MsgType.SAMPLE, 22) and not length_ok(MsgType.SAMPLE, 23)
    assert not length_ok(MsgType.SAMPLE, 16)  # no gauges
    assert not length_ok(MsgType.COMMAND, 8)
    assert not length_ok(0x7F, 0)  # unknown type
    with pytest.raises(ProtocolError):
        encode_frame(MsgType.COMMAND, 0, b"\x00" * 5)
    with pytest.raises(ProtocolError):
        parse(Frame(MsgType.CAPABILITIES, 0, b"\x01" * 49))  # gauge count vs length


def test_non_finite_command_is_representable_and_parses() -> None:
    """NaN travels (the device must refuse it, which the device tests check)."""
    [frame] = Decoder().feed(encode(Command(math.nan), 1))
    assert math.isnan(parse(frame).torque_nm)


def test_decoder_recovers_every_intact_frame_from_a_noisy_stream() -> None:
    """Seeded fuzz: garbage, corrupted copies and intact frames interleaved, cut into random
    chunks. Every intact frame comes out, in order; corrupted ones never do; the byte
    accounting closes; the chunking does not change the result."""
    rng = random.Random(20240601)
    pool = [encode(m, s) for m, s in MESSAGES]
    for _trial in range(150):
        stream = bytearray()
        sent: list[bytes] = []
        for _ in range(rng.randint(1, 8)):
            stream += rng.randbytes(rng.randint(0, 30))
            frame = bytearray(rng.choice(pool))
            if rng.random() < 0.3:
                frame[rng.randrange(2, len(frame))] ^= 1 << rng.randrange(8)
                stream += frame
            else:
                stream += frame
                sent.append(bytes(frame))
        d = Decoder()
        got: list[Frame] = []
        pos = 0
        while pos < len(stream):
            step = rng.randint(1, 40)
            got += d.feed(stream[pos : pos + step])
            pos += step
        recovered = [encode_frame(f.type, f.seq, f.payload) for f in got]
        # Garbage can, rarely, form a valid frame of its own; intact ones are all there.
        it = iter(recovered)
        assert all(any(r == s for r in it) for s in sent)
        assert d.bytes_in == d.bytes_in_frames + d.bytes_skipped + d.pending
        whole = Decoder()
        assert whole.feed(bytes(stream)) == got
        assert whole.counters() == d.counters()


def test_a_false_header_does_not_hide_the_frame_behind_it() -> None:
    real = encode(Sample(1, 2, 1, 3, 0.0, (1, 2, 3)), 4)
    fake_header = SYNC + bytes([22, MsgType.SAMPLE, 0, 0])  # plausible LEN: waits for 30 B
    d = Decoder()
    assert d.feed(fake_header + real) == [Frame(MsgType.SAMPLE, 4, real[6:-2])]
    assert d.crc_errors == 1 and d.bytes_skipped == len(fake_header)


def test_buffer_never_exceeds_one_frame() -> None:
    d = Decoder()
    d.feed(SYNC + bytes([136, MsgType.CAPABILITIES]) + b"\x00" * 100)
    assert d.pending < MAX_FRAME
    d.feed(b"\x00" * 1000)
    assert d.pending <= 1 and d.crc_errors == 1


def test_vector_file_is_current_and_the_python_side_replays_it() -> None:
    text = vectors.VECTOR_FILE.read_text()
    assert text == vectors.generate(), "run `python -m hw.vectors write` and commit the file"
    assert vectors.check(text) >= 450


def test_vector_check_notices_a_changed_byte() -> None:
    text = vectors.VECTOR_FILE.read_text()
    lines = text.splitlines()
    k = next(i for i, line in enumerate(lines) if line.startswith("expect data=a55a"))
    lines[k] = lines[k][:-2] + ("00" if not lines[k].endswith("00") else "01")
    with pytest.raises(AssertionError, match=f"line {k + 1}"):
        vectors.check("\n".join(lines))
