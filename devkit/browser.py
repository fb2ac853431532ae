"""Headless Chromium for the browser tests and the console benchmarks: the system's
``/usr/bin/chromium`` (Playwright never downloads a browser here) with WebGL through
SwiftShader, kept off the loop's CPU.

``--disable-gpu-compositing`` is added to the flags: with SwiftShader also doing the page
compositing, every 2-D canvas frame went through the software GPU and the strip charts ran at
3–8 frames/s on a 2-core machine; composited in software they run at 60 frames/s, and WebGL
(the 3D view) still renders through SwiftShader.
"""

from __future__ import annotations

import os
from pathlib import Path

from .cpus import suite_cpus

__all__ = ["CHROMIUM", "CHROMIUM_ARGS", "E2E_CHART_FPS", "niced_chromium"]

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


def niced_chromium(directory: Path) -> Path:
    """A launcher that keeps chromium off the control loop's CPU, at a lower priority.

    Here the browser shares the machine with the server, and software WebGL can take every
    core: the 1 kHz loop then misses deadlines by several milliseconds and the simulated beam
    goes unstable (a FAULT). The server pins its loop process to the last CPU; chromium is
    pinned to the others (``devkit.cpus.suite_cpus``, from the CPUs the suite started with,
    whatever this process is pinned to now). ``nice`` alone is not enough: running as root,
    chromium raises its own browser and GPU processes' priority. In the lab the browsers run
    on other machines.
    """
    cpus = suite_cpus()
    pin = f"taskset -c {','.join(map(str, cpus))} " if cpus else ""
    script = directory / "chromium"
    script.write_text(f'#!/bin/sh\nexec {pin}nice -n 10 {CHROMIUM} "$@"\n')
    script.chmod(0o755)
    return script
