"""Harness: a real uvicorn serving the real app (real ControlLoop, real SimRig) in a subprocess.

Used by the tests (``tests/server``, ``tests/e2e``) and the benchmarks (``bench/``).

The test binds a loopback socket to port 0 and hands it to the child as a file descriptor, so
the port is known and race-free; readiness is ``GET /api/health`` answering 200 (polled, not
slept). Each server gets its own data directory; stopping it sends SIGINT, which runs the
app's lifespan shutdown (stop, safe command, recordings closed). The server runs the shipped
safety limits, and gets every CPU back (``devkit.cpus``) to claim one for its loop.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from websockets.sync.client import connect

from server.client import StreamFrame

from .cpus import beside_preexec, server_preexec, server_started, server_stopped

SERVE = Path(__file__).with_name("serve_fd.py")
ROOT = Path(__file__).resolve().parents[1]
LECTURER_TOKEN = "lecturer-secret-token"


@dataclass
class LiveServer:
    """A running server process."""

    url: str
    port: int
    data_dir: Path
    proc: subprocess.Popen[bytes]
    env: dict[str, str] = field(default_factory=dict)
    log_path: Path | None = None

    def tail(self, n: int = 3000) -> str:
        """The end of the server's log (for an assertion's message)."""
        path = self.log_path or self.data_dir / "server.log"
        return path.read_text(errors="replace")[-n:]

    @property
    def ws_url(self) -> str:
        return self.url.replace("http://", "ws://") + "/api/stream"

    def stop(self, timeout: float = 15.0) -> int:
        """SIGINT (graceful lifespan shutdown), then SIGKILL if it hangs. Returns the code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        server_stopped()
        return self.proc.returncode


def lower_priority(nice: int) -> Callable[[], None]:
    """A ``preexec_fn`` for what runs beside the tests: off the loop's CPU, reniced."""
    return beside_preexec(nice)


def _server_preexec(nice: int, every_cpu: bool) -> Callable[[], None]:
    if not every_cpu:
        return beside_preexec(nice)

    def preexec() -> None:
        server_preexec()
        if nice:
            os.nice(nice)

    return preexec


def start_server(
    data_dir: Path, *, log_path: Path | None = None, nice: int = 0, **settings: str
) -> LiveServer:
    """Start a server with ``FLEXLAB_<KEY>=value`` settings and wait until it is healthy.

    The log goes to ``log_path`` (default ``data_dir/server.log``); ``nice`` lowers the
    priority of the server and its children (a server that runs beside other tests).
    """
    data_dir.mkdir(parents=True, exist_ok=True)
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    sock.listen(256)
    port = sock.getsockname()[1]
    env = {
        "FLEXLAB_DATA_DIR": str(data_dir),
        "FLEXLAB_VISER_PORT": "0",
        "FLEXLAB_LECTURER_TOKEN": LECTURER_TOKEN,
        "FLEXLAB_LOG_LEVEL": "warning",
        "FLEXLAB_SIMULATE_MAX_DURATION_S": "5",
        # No FLEXLAB_LOOP_LIMITS: the servers run the shipped safety limits (5 ms stall,
        # 100 overruns/s). Tests about those limits pass their own.
    }
    env.update({f"FLEXLAB_{k.upper()}": str(v) for k, v in settings.items()})
    full_env = {**os.environ, **env, "PYTHONPATH": str(ROOT)}
    log_path = log_path or data_dir / "server.log"
    log = open(log_path, "ab")  # noqa: SIM115 - lives as long as the process
    claims = str(settings.get("loop_isolate_cpu", "true")) != "false"  # a CPU for its loop
    proc = subprocess.Popen(
        [sys.executable, str(SERVE), str(sock.fileno())],
        pass_fds=(sock.fileno(),),
        env=full_env,
        cwd=ROOT,
        stdout=log,
        stderr=subprocess.STDOUT,
        # A server whose loop claims a CPU gets every CPU back; one told not to stays on the
        # suite's CPUs (its unpinned loop then never spins beside another server's).
        preexec_fn=_server_preexec(nice, claims),
    )
    if claims:
        server_started(proc)
    sock.close()
    url = f"http://127.0.0.1:{port}"
    server = LiveServer(url, port, data_dir, proc, env, log_path)
    # A bound, not a wait: a loaded 2-core machine has taken 8-30 s to import and start.
    deadline = time.monotonic() + 120.0
    with httpx.Client(timeout=1.0) as client:
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"server exited with {proc.returncode}:\n{server.tail()}")
            try:
                if client.get(url + "/api/health").status_code == 200:
                    return server
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                server.stop()
                raise RuntimeError(f"server not healthy within 120 s:\n{server.tail()}")
            time.sleep(0.05)


class StreamRecorder:
    """A websocket client in a thread keeping every frame (arrival time included)."""

    def __init__(self, url: str, *, decimate: int = 1) -> None:
        self.url = f"{url}?decimate={decimate}"
        self.frames: list[StreamFrame] = []
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._main, daemon=True)

    def __enter__(self) -> StreamRecorder:
        self._thread.start()
        assert self._ready.wait(10), "stream did not connect"
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(10)

    def _main(self) -> None:
        with connect(self.url, max_size=None) as ws:
            self._ready.set()
            while not self._stop.is_set():
                try:
                    text = ws.recv(timeout=0.5)
                except TimeoutError:
                    continue
                self.frames.append(StreamFrame.parse(text))

    def wait_for_seq(self, seq: int, timeout: float = 10.0) -> None:
        """Wait until a frame holding loop sample ``seq`` (or a later one) arrived."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.frames and self.frames[-1].sample_seqs[-1] >= seq:
                return
            time.sleep(0.02)
        raise AssertionError(f"sample {seq} never streamed")

    def samples_by_seq(self) -> dict[int, np.ndarray]:
        out: dict[int, np.ndarray] = {}
        for frame in self.frames:
            for seq, row in zip(frame.sample_seqs, frame.samples, strict=True):
                out[int(seq)] = row
        return out


def wait_for(predicate: Any, timeout: float, what: str) -> Any:
    """Poll ``predicate()`` until it returns something truthy (returned), within ``timeout``."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not within {timeout} s")
        time.sleep(0.02)  # polling interval, bounded by the deadline


def wait_run_closed(client: Any, run_id: int, timeout: float = 15.0) -> dict:
    """A run's metadata once the recorder closed it (polled: the server decides when)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        meta = client.get(f"/api/runs/{run_id}").json()
        if meta["status"] not in ("recording", "finishing"):
            return meta
        time.sleep(0.05)  # polling interval, bounded by the deadline
    raise AssertionError(f"run {run_id} not closed: {meta}")
