"""Harness of the browser tests: a real lab server in a subprocess, and how to start chromium.

The server (``server.main.run_server`` with the sim backend, viser on an ephemeral port) runs
in a subprocess on a loopback socket bound here to port 0, so the port is known before it
starts; readiness is ``GET /api/health`` answering 200, polled. Chromium is the system's
``/usr/bin/chromium`` (Playwright never downloads a browser here) with WebGL through SwiftShader.

``--disable-gpu-compositing`` is added to the flags: with SwiftShader also doing the page
compositing, every 2-D canvas frame went through the software GPU and the strip charts ran at
3–8 frames/s on a 2-core machine; composited in software they run at 60 frames/s, and WebGL
(the 3D view) still renders through SwiftShader.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[2]
ARTIFACTS = ROOT / "artifacts" / "screenshots"
CHROMIUM = os.environ.get("FLEXLAB_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-gpu-compositing",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-quic",
]
LECTURER_TOKEN = "e2e-lecturer-token"
#: The console's chart frame rate in these tests (``?fps=``): on the 2-vCPU machines they run
#: on, a page drawing at 60 frames/s beside the server raised the 1 kHz loop's overruns from
#: ~30/s to 80–90/s, close to the supervisor's FAULT limit of 100/s; at 30 frames/s (the
#: console's required minimum) they stayed near 50–65/s.
E2E_CHART_FPS = 30


_LAUNCH = (
    "import socket, sys\n"
    "from server.config import Settings\n"
    "from server.main import run_server\n"
    "run_server(Settings(), sockets=[socket.socket(fileno=int(sys.argv[1]))])\n"
)


@dataclass
class Server:
    url: str
    proc: subprocess.Popen[bytes]
    log: Path

    def tail(self, n: int = 3000) -> str:
        return self.log.read_text(errors="replace")[-n:]


def start_server(data_dir: Path, **settings: str) -> Server:
    """Start the server with ``FLEXLAB_<KEY>=value`` for each setting; wait until healthy."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    sock.listen(256)
    url = f"http://127.0.0.1:{sock.getsockname()[1]}"
    env = {
        **os.environ,
        "PYTHONPATH": str(ROOT),
        "FLEXLAB_DATA_DIR": str(data_dir / "runs"),
        "FLEXLAB_VISER_PORT": "0",
        "FLEXLAB_LECTURER_TOKEN": LECTURER_TOKEN,
        "FLEXLAB_LOG_LEVEL": "warning",
        **{f"FLEXLAB_{key.upper()}": str(value) for key, value in settings.items()},
    }
    log = data_dir / "server.log"
    with open(log, "ab") as out:
        proc = subprocess.Popen(
            [sys.executable, "-c", _LAUNCH, str(sock.fileno())],
            pass_fds=(sock.fileno(),),
            env=env,
            cwd=ROOT,
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,  # its own process group: stop_server can end its children
        )
    sock.close()
    server = Server(url, proc, log)
    deadline = time.monotonic() + 60.0
    with httpx.Client(timeout=2.0) as client:
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"server exited with {proc.returncode}:\n{server.tail()}")
            try:
                if client.get(url + "/api/health").status_code == 200:
                    return server
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                stop_server(server)
                raise RuntimeError(f"server not healthy within 60 s:\n{server.tail()}")
            time.sleep(0.1)  # polling interval of the readiness check


def stop_server(server: Server) -> int:
    if server.proc.poll() is None:
        server.proc.send_signal(signal.SIGINT)
        try:
            server.proc.wait(20)
        except subprocess.TimeoutExpired:
            os.killpg(server.proc.pid, signal.SIGKILL)
            server.proc.wait(5)
    return server.proc.returncode


def niced_chromium(directory: Path) -> Path:
    """A launcher that keeps chromium off the control loop's CPU, at a lower priority.

    Here the browser shares the machine with the server, and software WebGL can take every
    core: the 1 kHz loop then misses deadlines by several milliseconds and the simulated beam
    goes unstable (a FAULT). The server pins its loop process to the last CPU
    (``loop_isolate_cpu``); chromium is pinned to the others. ``nice`` alone is not enough:
    running as root, chromium raises its own browser and GPU processes' priority. In the lab
    the browsers run on other machines.
    """
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    pin = f"taskset -c {','.join(map(str, cpus[:-1]))} " if len(cpus) >= 2 else ""
    script = directory / "chromium"
    script.write_text(f'#!/bin/sh\nexec {pin}nice -n 10 {CHROMIUM} "$@"\n')
    script.chmod(0o755)
    return script


def save_readme_shot(source: Path) -> None:
    """The console screenshot the README shows."""
    target = ROOT / "docs" / "img" / "console.png"
    target.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(source, target)
