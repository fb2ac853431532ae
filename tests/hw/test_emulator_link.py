"""The emulator's wire (``hw.emulator.link.PtyLink``) on its own: a real pty, no device thread.

Each fault switch is checked by reading the pty's slave side as a host would: corruption flips
exactly one bit and never the sync bytes (so a host always detects it), latency holds frames and
keeps their order, silence transmits nothing, and a host that does not read fills the UART
buffer, after which frames are dropped and counted.
"""

from __future__ import annotations

import os
import tty
from collections.abc import Iterator

import pytest

from hw.emulator.link import TX_CAP_BYTES, PtyLink
from hw.protocol import Command, encode

FRAMES = [encode(Command(0.1 * k), k) for k in range(6)]  # 12 bytes each, distinct


@pytest.fixture
def link() -> Iterator[tuple[PtyLink, int]]:
    wire = PtyLink(seed=1)
    wire.open()
    host = os.open(wire.pty_name, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    tty.setraw(host)
    try:
        yield wire, host
    finally:
        os.close(host)
        wire.close()


def read_all(fd: int) -> bytes:
    out = b""
    while True:
        try:
            chunk = os.read(fd, 65536)
        except BlockingIOError:
            return out
        if not chunk:
            return out
        out += chunk


def test_corruption_flips_one_bit_of_every_nth_frame_never_the_sync(
    link: tuple[PtyLink, int],
) -> None:
    wire, host = link
    wire.corrupt_every = 2
    wire.transmit(b"".join(FRAMES), now=0.0)
    got = read_all(host)
    assert len(got) == sum(map(len, FRAMES)) and wire.tx_frames == 6 and wire.tx_corrupted == 3
    off = 0
    for k, frame in enumerate(FRAMES):
        sent = got[off : off + len(frame)]
        off += len(frame)
        flipped = sum(bin(a ^ b).count("1") for a, b in zip(sent, frame, strict=True))
        assert flipped == (1 if (k + 1) % 2 == 0 else 0), k
        assert sent[:2] == frame[:2]  # the sync pair is intact


def test_latency_holds_frames_and_keeps_their_order(link: tuple[PtyLink, int]) -> None:
    wire, host = link
    wire.latency_s = 0.5
    wire.transmit(FRAMES[0] + FRAMES[1], now=10.0)
    wire.latency_s = 0.0  # switched off: the next frame still queues behind the held ones
    wire.transmit(FRAMES[2], now=10.1)
    assert read_all(host) == b"" and wire.next_delayed_s() == pytest.approx(10.5)
    wire.flush(now=10.49)
    assert read_all(host) == b""
    wire.flush(now=10.5)
    assert read_all(host) == FRAMES[0] + FRAMES[1] + FRAMES[2]


def test_silence_transmits_nothing_and_counts_it(link: tuple[PtyLink, int]) -> None:
    wire, host = link
    wire.silent = True
    wire.transmit(b"".join(FRAMES), now=0.0)
    assert read_all(host) == b"" and wire.tx_muted == 6
    wire.clear_switches()
    wire.transmit(FRAMES[0], now=0.0)
    assert read_all(host) == FRAMES[0]


def test_a_host_that_does_not_read_fills_the_buffer_then_frames_drop(
    link: tuple[PtyLink, int],
) -> None:
    wire, host = link
    sent = 0
    while wire.tx_dropped == 0:  # the pty's own buffer fills first, then the UART's
        wire.transmit(FRAMES[sent % 6], now=0.0)
        sent += 1
        assert sent < 100_000
    assert wire.tx_pending
    received = read_all(host)
    while wire.tx_pending:
        wire.flush(now=0.0)
        received += read_all(host)
    # Whole frames only: every byte that left belongs to a frame that was not dropped.
    assert len(received) == 12 * (sent - wire.tx_dropped)
    assert len(received) >= TX_CAP_BYTES


def test_input_is_read_and_counted_and_an_unplugged_link_reads_nothing(
    link: tuple[PtyLink, int],
) -> None:
    wire, host = link
    os.write(host, FRAMES[0])
    assert wire.read() == FRAMES[0] and wire.rx_bytes == 12
    assert wire.read() == b""
    wire.close()
    assert not wire.plugged and wire.read() == b""
