"""The emulated board's USB serial link: a pty pair, a stable symlink and the wire's faults.

``PtyLink`` opens a pty (``os.openpty``) in raw mode, optionally symlinks a stable path to the
slave side, and carries bytes both ways. On the way out it applies the fault switches a real
cable or board can show: ``silent`` (nothing transmitted), ``corrupt_every`` (one bit flipped in
every Nth frame, never the sync byte, so the host always detects it), ``latency_s`` (every frame
held that long, in order) and a full UART transmit buffer that drops frames a host does not read.

Not thread-safe by itself: the emulator calls it under its lock.
"""

from __future__ import annotations

import collections
import os
import tty
from pathlib import Path

import numpy as np

from ..protocol import CRC_LEN, HEADER_LEN

__all__ = ["PtyLink", "TX_CAP_BYTES"]

#: Emulated UART transmit buffer [bytes]; frames beyond it are dropped.
TX_CAP_BYTES = 8192


class PtyLink:
    """A pty standing in for the board's USB serial port (see the module docstring)."""

    def __init__(self, link: str | os.PathLike[str] | None = None, *, seed: int | None = 0):
        self.link = Path(link) if link is not None else None
        self.master: int | None = None
        self._slave: int | None = None
        self.pty_name = ""
        self.silent = False
        self.corrupt_every = 0
        self.latency_s = 0.0
        self._rng = np.random.default_rng(seed)
        self.reset_counters()

    def reset_counters(self) -> None:
        self.tx_frames = 0
        self.tx_corrupted = 0
        self.tx_muted = 0
        self.tx_dropped = 0
        self.rx_bytes = 0
        self._txbuf = bytearray()
        self._delayed: collections.deque[tuple[float, bytes]] = collections.deque()

    @property
    def port(self) -> str:
        """The path a host opens: the link when one was asked for, else the pty slave."""
        return str(self.link) if self.link is not None else self.pty_name

    @property
    def plugged(self) -> bool:
        return self.master is not None

    @property
    def tx_pending(self) -> bool:
        """Bytes wait in the transmit buffer (the host is slow to read)."""
        return bool(self._txbuf)

    def next_delayed_s(self) -> float | None:
        """When the oldest held (latency) frame is due [time.monotonic() s], if any."""
        return self._delayed[0][0] if self._delayed else None

    def open(self) -> str:
        """Create the pty (and the link to it); returns ``port``."""
        if self.master is not None:
            return self.port
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line editing, before any host opens it
        os.set_blocking(master, False)
        self.master, self._slave = master, slave
        self.pty_name = os.ttyname(slave)
        if self.link is not None:
            self.link.parent.mkdir(parents=True, exist_ok=True)
            tmp = self.link.with_name(self.link.name + ".tmp")
            if tmp.is_symlink() or tmp.exists():
                tmp.unlink()
            os.symlink(self.pty_name, tmp)
            os.replace(tmp, self.link)
        return self.port

    def close(self) -> None:
        """Close the pty, drop what was in flight and remove the link (a cable pull)."""
        for fd in (self.master, self._slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self.master = self._slave = None
        self.clear()
        if self.link is not None and self.link.is_symlink():
            try:
                self.link.unlink()
            except FileNotFoundError:
                pass

    def clear(self) -> None:
        """Drop queued and held frames (the board rebooted)."""
        self._txbuf.clear()
        self._delayed.clear()

    def clear_switches(self) -> None:
        self.silent = False
        self.corrupt_every = 0
        self.latency_s = 0.0

    def read(self) -> bytes:
        """What the host sent since the last read (b"" when nothing, or no host is attached)."""
        if self.master is None:
            return b""
        try:
            data = os.read(self.master, 4096)
        except BlockingIOError:
            return b""
        except OSError:
            return b""  # no slave open right now (EIO): nothing to read
        self.rx_bytes += len(data)
        return data

    def transmit(self, data: bytes, now: float) -> None:
        """Send whole frames through the fault switches; ``now`` is time.monotonic() [s]."""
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
        self.flush(now)

    def _queue(self, frame: bytes) -> None:
        if len(self._txbuf) + len(frame) > TX_CAP_BYTES:
            self.tx_dropped += 1  # the host is not reading: a full UART buffer drops frames
            return
        self._txbuf += frame

    def flush(self, now: float) -> None:
        """Move due held frames to the buffer and write as much of it as the pty takes."""
        while self._delayed and self._delayed[0][0] <= now:
            self._queue(self._delayed.popleft()[1])
        if not self._txbuf or self.master is None:
            return
        try:
            n = os.write(self.master, self._txbuf)
        except BlockingIOError:
            return
        except OSError:
            self._txbuf.clear()
            return
        del self._txbuf[:n]
