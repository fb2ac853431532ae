"""The server tests' harness: the shared one in ``devkit.live_server`` (the benchmarks use it too).

Kept so that tests import it by its old name; new code imports ``devkit.live_server``.
"""

from devkit.live_server import (
    LECTURER_TOKEN,
    ROOT,
    SERVE,
    LiveServer,
    StreamRecorder,
    lower_priority,
    start_server,
    wait_for,
    wait_run_closed,
)

__all__ = [
    "LECTURER_TOKEN",
    "ROOT",
    "SERVE",
    "LiveServer",
    "StreamRecorder",
    "lower_priority",
    "start_server",
    "wait_for",
    "wait_run_closed",
]
