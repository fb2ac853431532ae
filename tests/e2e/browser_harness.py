"""Harness of the browser tests: a real lab server in a subprocess, and how to start chromium.

The server is the server tests' (``tests/server/server_harness.py``: the sim backend, viser
on an ephemeral port, a loopback socket bound to port 0 handed to the subprocess). Chromium is
the system's ``/usr/bin/chromium`` (Playwright never downloads a browser here) with WebGL
through SwiftShader.

``--disable-gpu-compositing`` is added to the flags: with SwiftShader also doing the page
compositing, every 2-D canvas frame went through the software GPU and the strip charts ran at
3–8 frames/s on a 2-core machine; composited in software they run at 60 frames/s, and WebGL
(the 3D view) still renders through SwiftShader.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

# The server tests' harness: a real uvicorn in a subprocess on a loopback socket it was
# handed, healthy when start_server returns.
from tests.server.server_harness import LiveServer, start_server

__all__ = ["ARTIFACTS", "CHROMIUM", "CHROMIUM_ARGS", "E2E_CHART_FPS", "Server", "start_server",
           "stop_server", "niced_chromium", "save_readme_shot"]  # fmt: skip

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
#: The console's chart frame rate in these tests (``?fps=``): on the 2-vCPU machines they run
#: on, a page drawing at 60 frames/s beside the server raised the 1 kHz loop's overruns from
#: ~30/s to 80–90/s, close to the supervisor's FAULT limit of 100/s; at 30 frames/s (the
#: console's required minimum) they stayed near 50–65/s.
E2E_CHART_FPS = 30


Server = LiveServer


def stop_server(server: LiveServer) -> int:
    return server.stop(20.0)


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
