"""The emulator in a child process, driven over its stdin/stdout: shared by the hardware tests
(``tests/hw``) and the serial benchmark (``bench/bench_serial.py``)."""

from __future__ import annotations

import collections
import json
import os
import queue
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any, TextIO

__all__ = ["EmulatorProcess"]


class EmulatorProcess:
    """An emulator in its own process (its own GIL), driven over its stdin/stdout
    (``python -m hw.emulator``, the CLI behind ``flexlab emulator``).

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
