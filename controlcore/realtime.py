"""The real-time set-up of a control loop process, in one place.

- ``claim_cpu()``: choose a CPU for a loop that no other FlexLink loop on this machine holds
  (one lock file per CPU, ``fcntl.flock``, released by the kernel when the holder exits, even
  on SIGKILL). The first CPU is never claimed: the servers' threads, browsers and the rest of
  the machine keep it. When every other CPU is held, the claim says so (``cpu=None`` and a
  ``note`` naming the holders) and the loop runs unpinned rather than on a CPU where another
  loop spins.
- ``keep_caller_off(cpu)``: pin the calling thread (and the threads it starts later, such as
  uvicorn's and viser's) to the other CPUs.
- ``setup_loop_process(cpu)``: in the loop's process — affinity, priority, switch interval;
  ``setup_loop_thread(s)``: the switch interval for a loop thread inside a server.
- ``freeze_heap()``: after start-up, move every object out of the collector's sight.
- ``child_environment()``: one BLAS thread in a loop process.
"""

from __future__ import annotations

import contextlib
import fcntl
import gc
import os
import sys
import tempfile
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

__all__ = [
    "CpuClaim",
    "SWITCH_INTERVAL_S",
    "child_environment",
    "claim_cpu",
    "cpu_lock_dir",
    "freeze_heap",
    "keep_caller_off",
    "setup_loop_process",
    "setup_loop_thread",
]

#: The loop process's interpreter switch interval [s]: a command thread that computes holds
#: the GIL for at most this long before the loop thread takes it back.
SWITCH_INTERVAL_S = 2e-4
_PRIORITY = -10  # nice value of a loop process (needs root or CAP_SYS_NICE; else ignored)
_RT_PRIORITY = 10  # SCHED_FIFO priority of a pinned loop process (same rule), below the kernel's


@dataclass
class CpuClaim:
    """A CPU held for one loop (``cpu=None``: none could be had, ``note`` says why)."""

    cpu: int | None
    note: str = ""
    _fd: int | None = field(default=None, repr=False)

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor drops the flock
            self._fd = None

    def to_dict(self) -> dict[str, int | str | None]:
        return {"cpu": self.cpu, "note": self.note}


def cpu_lock_dir() -> Path:
    """Where the per-CPU lock files live: machine-wide, so two users' servers see each other
    (``FLEXLAB_CPU_LOCK_DIR`` overrides)."""
    given = os.environ.get("FLEXLAB_CPU_LOCK_DIR")
    return Path(given) if given else Path(tempfile.gettempdir()) / "flexlab-cpu"


def _allowed_cpus() -> list[int]:
    return sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []


#: The process's CPUs at start-up, before ``keep_caller_off`` narrowed any thread's set.
_PROCESS_CPUS = _allowed_cpus()


def claim_cpu(directory: Path | None = None, cpus: list[int] | None = None) -> CpuClaim:
    """Hold the highest allowed CPU but the first that no other loop holds."""
    cpus = sorted(cpus) if cpus is not None else _PROCESS_CPUS
    if len(cpus) < 2:
        return CpuClaim(None, f"{len(cpus)} CPU available: the loop shares it, unpinned")
    directory = directory or cpu_lock_dir()
    try:
        directory.mkdir(parents=True, exist_ok=True)
        os.chmod(directory, 0o1777)  # every user's loops lock here
    except OSError:
        pass  # made by another user; their mode stands
    held: list[str] = []
    for cpu in reversed(cpus[1:]):
        path = directory / f"cpu{cpu}.lock"
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        except OSError as exc:
            held.append(f"cpu {cpu}: {exc.strerror}")
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
            os.close(fd)
            held.append(f"cpu {cpu} by pid {holder}")
            continue
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        return CpuClaim(cpu, "", fd)
    return CpuClaim(None, f"every loop CPU is held by another loop ({', '.join(held)}); unpinned")


def keep_caller_off(cpu: int) -> Callable[[], None]:
    """Pin the calling thread to every allowed CPU but ``cpu``; returns an undo (which only
    acts when called from the same thread)."""
    before = set(_allowed_cpus())
    others = before - {cpu}
    if not others:
        return lambda: None
    os.sched_setaffinity(0, others)
    ident = threading.get_ident()

    def undo() -> None:
        if threading.get_ident() == ident:
            os.sched_setaffinity(0, before)

    return undo


#: Environment of a loop process: one BLAS/OpenMP thread. Its matrices are tiny, and on a
#: loaded machine a BLAS thread pool made them ~20× slower (H6 measured 1.9 → 41 ms).
_CHILD_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


@contextlib.contextmanager
def child_environment() -> Iterator[None]:
    """Around starting a loop process: it inherits ``_CHILD_ENV`` (numpy reads it at import,
    which in a spawned child happens before any of its code runs)."""
    saved = {k: os.environ.get(k) for k in _CHILD_ENV}
    os.environ.update(_CHILD_ENV)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def setup_loop_process(cpu: int | None) -> None:
    """In the loop's process, before anything else: a core of its own (if claimed), a higher
    weight than the server's threads where allowed, and a short switch interval.

    The command thread and the loop thread share this process's GIL and this one CPU (on
    another CPU the command thread, holding the GIL, gets preempted by the server's threads
    and stalls the loop for milliseconds).
    """
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
        except OSError:
            pass
        try:
            os.setpriority(os.PRIO_PROCESS, 0, _PRIORITY)
        except OSError:
            pass  # not root: the loop still runs, only less protected
        try:
            # Real-time FIFO on its own CPU: a browser's software WebGL beside the server
            # (root raises its own priority) then cannot stall a cycle. The loop sleeps most
            # of each period, and the kernel keeps 5 % of the CPU for others regardless.
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(_RT_PRIORITY))
        except (OSError, AttributeError):
            pass  # not permitted (no root / CAP_SYS_NICE, or a container without RT)
    sys.setswitchinterval(SWITCH_INTERVAL_S)


def setup_loop_thread(switch_interval_s: float) -> None:
    """For a loop thread inside a server process: Python's default 5 ms switch interval would
    let any busy thread delay a cycle by 5 ms."""
    sys.setswitchinterval(switch_interval_s)


def freeze_heap() -> None:
    """Everything built so far lives as long as the process: move it out of the collector's
    sight, so that a collection triggered by a command's garbage scans only young objects
    (a full collection over numpy/scipy/pydantic's objects holds the GIL for ~10 ms)."""
    gc.collect()
    gc.freeze()
