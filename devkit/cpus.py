"""Where the suite's own processes run: off the CPU a test server's loop claims, while one does.

A server's loop process claims the highest CPU but the first (``controlcore.realtime``), at
SCHED_FIFO. On this 2-core VM a pinned FIFO loop was still late by up to 8 ms when other
work could run on its CPU, and by 0.19 ms when that work was kept on the other CPU (issue
22's probe). So while a test server runs (``server_started``/``server_stopped``), the test
process, its clients and whatever it starts keep to the other CPUs, as a student's browser on
another machine would; so do Chromium and the jobs that run beside the tests, always
(``suite_only``, ``beside_preexec``). A server gets every CPU back (``server_preexec``) and
places its loop and threads itself. With no server running (the unit tests) the suite has
every CPU.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import threading
from collections.abc import Callable, Iterator

from controlcore import realtime

__all__ = [
    "LOOP_CPU",
    "MACHINE_CPUS",
    "beside_preexec",
    "server_preexec",
    "server_started",
    "server_stopped",
    "suite_cpus",
    "suite_only",
]

#: Every CPU this process could use when it started (before any pinning).
MACHINE_CPUS: tuple[int, ...] = tuple(
    sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else ()
)
#: The CPU the first server's loop claims (None on a single CPU).
LOOP_CPU: int | None = MACHINE_CPUS[-1] if len(MACHINE_CPUS) >= 2 else None

_lock = threading.Lock()
_servers: list[subprocess.Popen[bytes]] = []
_undo: Callable[[], None] | None = None


def suite_cpus() -> list[int]:
    """The CPUs the suite's own processes use beside a server: all but the loop's."""
    return [c for c in MACHINE_CPUS if c != LOOP_CPU] or list(MACHINE_CPUS)


def _update() -> None:
    global _undo
    _servers[:] = [p for p in _servers if p.poll() is None]
    if _servers and _undo is None and LOOP_CPU is not None:
        _undo = realtime.keep_caller_off(LOOP_CPU)  # every thread of the test process
    elif not _servers and _undo is not None:
        _undo()
        _undo = None


def server_started(proc: subprocess.Popen[bytes]) -> None:
    """A server whose loop claims a CPU is running: the test process keeps off that CPU."""
    with _lock:
        _servers.append(proc)
        _update()


def server_stopped() -> None:
    """Some server ended: once none runs, the test process has every CPU again."""
    with _lock:
        _update()


@contextlib.contextmanager
def suite_only() -> Iterator[None]:
    """Around starting a process that runs beside the servers (a browser, its driver): the
    calling thread, and so the child it starts, on the suite's CPUs."""
    if LOOP_CPU is None:
        yield
        return
    before = os.sched_getaffinity(0)
    os.sched_setaffinity(0, suite_cpus())
    try:
        yield
    finally:
        os.sched_setaffinity(0, before)


def server_preexec() -> None:
    """In a server's child before exec: every CPU back, for its loop to claim one."""
    if MACHINE_CPUS:
        with contextlib.suppress(OSError):  # inside a narrower cpuset: it places itself
            os.sched_setaffinity(0, MACHINE_CPUS)


def beside_preexec(nice: int = 0) -> Callable[[], None]:
    """A ``preexec_fn`` for what runs beside the tests: the suite's CPUs, reniced by ``nice``."""

    def preexec() -> None:
        with contextlib.suppress(OSError):
            os.sched_setaffinity(0, suite_cpus())
        if nice:
            os.nice(nice)

    return preexec
