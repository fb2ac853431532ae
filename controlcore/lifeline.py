"""A lifeline between the loop's thread and the server: it breaks the instant the thread dies.

Why not the process's sentinel: a killed loop process is reported by ``waitpid`` only once the
kernel has torn its address space down, ~9 ms after SIGKILL on this machine, nine missed
samples at 1 kHz. A *robust*, process-shared pthread mutex is released by the kernel as its
holder's thread begins to exit, before that teardown: the loop thread locks it once and never
unlocks it, and a waiter in the server gets ``EOWNERDEAD`` within microseconds of the death
(measured: 0.15 ms after SIGKILL, against 9 ms for the sentinel). It also catches the loop
thread ending while its process lives on, which the sentinel cannot.

Linux/glibc only (``pthread_mutexattr_setrobust``); elsewhere, or with the environment variable
``FLEXLAB_LOOP_LIFELINE=off``, ``Lifeline.usable`` is False and the caller falls back to the
sentinel. The waiter blocks inside the C call with the GIL
released: no polling, no cost while the loop lives.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import os
import threading
import time
from typing import Any

__all__ = ["Lifeline"]

_MUTEX_BYTES = 128  # >= sizeof(pthread_mutex_t) on every glibc/musl ABI (40-64 bytes)
_ATTR_BYTES = 16  # >= sizeof(pthread_mutexattr_t) (4-8 bytes)
_PTHREAD_PROCESS_SHARED = 1
_PTHREAD_MUTEX_ROBUST = 1
_HOLD_RETRY_S = 1e-4  # the holder's bounded wait while a waiter probes the mutex


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


def _libc() -> Any:
    name = ctypes.util.find_library("c")
    if name is None:
        return None
    try:
        lib = ctypes.CDLL(name, use_errno=True)  # CDLL: calls release the GIL
    except OSError:
        return None
    needed = (
        "pthread_mutexattr_init",
        "pthread_mutexattr_setpshared",
        "pthread_mutexattr_setrobust",
        "pthread_mutex_init",
        "pthread_mutex_trylock",
        "pthread_mutex_timedlock",
        "pthread_mutex_unlock",
    )
    return lib if all(hasattr(lib, fn) for fn in needed) else None


# FLEXLAB_LOOP_LIFELINE=off: the sentinel only (a diagnostic switch; bench_loop_death's baseline)
_LIBC = None if os.environ.get("FLEXLAB_LOOP_LIFELINE", "on") == "off" else _libc()


class Lifeline:
    """A robust process-shared mutex in shared memory (see the module docstring).

    Build it in the parent with a multiprocessing context and hand it to the child as a
    ``Process`` argument; the child's loop thread calls :meth:`hold` once, the parent's
    watcher calls :meth:`wait` until it returns True.
    """

    def __init__(self, ctx: Any) -> None:
        self._buf = ctx.RawArray(ctypes.c_char, _MUTEX_BYTES)
        self.usable = _LIBC is not None and self._init_mutex()
        self._broken = False
        self._probe = threading.Lock()  # one waiter at a time in this process

    def _init_mutex(self) -> bool:
        attr = ctypes.create_string_buffer(_ATTR_BYTES)
        if _LIBC.pthread_mutexattr_init(attr) != 0:
            return False
        ok = (
            _LIBC.pthread_mutexattr_setpshared(attr, _PTHREAD_PROCESS_SHARED) == 0
            and _LIBC.pthread_mutexattr_setrobust(attr, _PTHREAD_MUTEX_ROBUST) == 0
            and _LIBC.pthread_mutex_init(self._buf, attr) == 0
        )
        if hasattr(_LIBC, "pthread_mutexattr_destroy"):
            _LIBC.pthread_mutexattr_destroy(attr)
        return ok

    def __getstate__(self) -> dict[str, Any]:
        return {"_buf": self._buf, "usable": self.usable}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self._buf = state["_buf"]
        self.usable = state["usable"] and _LIBC is not None
        self._broken = False
        self._probe = threading.Lock()

    def hold(self) -> None:
        """In the loop thread, once: lock, never unlock (the thread's exit releases it)."""
        if not self.usable:
            return
        # trylock, not lock: a waiter probing at this moment holds it for microseconds, and
        # the loop thread must not block on another process (bounded: startup only).
        deadline = time.monotonic() + 1.0
        while _LIBC.pthread_mutex_trylock(self._buf) != 0:
            if time.monotonic() > deadline:
                self.usable = False  # cannot hold it: the parent uses the sentinel
                return
            time.sleep(_HOLD_RETRY_S)

    def wait(self, timeout_s: float) -> bool:
        """Block up to ``timeout_s``; True once the holder's thread has died.

        Before the holder has taken it (a loop just starting) this returns False at once,
        after the same bounded wait, so the caller simply asks again.
        """
        if self._broken:
            return True
        with self._probe:
            rc = _LIBC.pthread_mutex_trylock(self._buf)
            if rc == 0:  # nobody holds it yet
                _LIBC.pthread_mutex_unlock(self._buf)
                time.sleep(min(timeout_s, 0.01))
                return False
            if rc != errno.EOWNERDEAD:
                rc = _LIBC.pthread_mutex_timedlock(self._buf, ctypes.byref(_abstime(timeout_s)))
            if rc == errno.EOWNERDEAD:
                self._broken = True  # kept locked: this lifeline is spent
                return True
            if rc == 0:  # taken between the two calls, before the holder: not held yet
                _LIBC.pthread_mutex_unlock(self._buf)
            return False


def _abstime(timeout_s: float) -> _Timespec:
    """pthread_mutex_timedlock's deadline: CLOCK_REALTIME, absolute."""
    when = time.time() + max(0.0, timeout_s)
    sec = int(when)
    return _Timespec(sec, int((when - sec) * 1e9))
