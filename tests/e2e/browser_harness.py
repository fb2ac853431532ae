"""Harness of the browser tests: a real lab server in a subprocess, and how to start chromium.

Both are the shared ones in ``devkit`` (the benchmarks use them too): the server is
``devkit.live_server``'s (the sim backend, viser on an ephemeral port, a loopback socket bound to
port 0 handed to the subprocess, the shipped safety limits); chromium is ``devkit.browser``'s.
Screenshots go to ``artifacts/`` only: the suite never writes a tracked file (the README's
image is updated by hand, from ``artifacts/screenshots``).
"""

from __future__ import annotations

from pathlib import Path

from devkit.browser import CHROMIUM, CHROMIUM_ARGS, E2E_CHART_FPS, niced_chromium
from devkit.live_server import LiveServer, start_server

__all__ = ["ARTIFACTS", "CHROMIUM", "CHROMIUM_ARGS", "E2E_CHART_FPS", "Server", "start_server",
           "stop_server", "niced_chromium"]  # fmt: skip

ROOT = Path(__file__).resolve().parents[2]
ARTIFACTS = ROOT / "artifacts" / "screenshots"


Server = LiveServer


def stop_server(server: LiveServer) -> int:
    return server.stop(20.0)
