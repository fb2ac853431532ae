"""Run a ``ControlLoop`` in its own process, so no other Python thread can hold it up.

Why a process: measured on this machine (bench/RESULTS.md, "Control loop"), ``time.sleep``
overshoots by ~0.1 ms typically and ~1 ms at p99, so a 1 kHz loop has to spin the last part
of each period; and a spinning thread inside the server would keep the GIL from uvicorn and
viser (and they from it) for up to the 5 ms switch interval. In a process of its own the loop
spins on its own core, the server keeps the other.

``LoopProcess`` offers the same methods as ``ControlLoop`` (set_controller, set_gains,
set_reference, run, stop, estop, reset, status, replace_backend, shutdown, ring, layout), so
the server does not care which one it holds. Commands travel over a pipe and are applied by the
child's loop at a cycle boundary; samples come back through a ``SampleRing`` in shared memory,
read without locks. If the child dies, the parent reports FAULT and ``reset()`` starts a new
child; on a physical rig the device's own watchdog has zeroed the torque within 50 ms.
"""

from __future__ import annotations

import gc
import multiprocessing as mp
import os
import sys
import threading
import time
import traceback
from collections.abc import Callable
from typing import Any

from .loop import ControlLoop, LoopCommandError, LoopStats
from .model import FlexLinkModel
from .params import FlexLinkParams
from .ring import SampleRing
from .safety import Mode
from .signals import SampleLayout

__all__ = ["LoopProcess"]

_CTX = mp.get_context("spawn")  # fork is unsafe beside uvicorn's and viser's threads
_SWITCH_INTERVAL_S = 2e-4
_READ_ONLY = frozenset({"status"})  # the calls that change nothing in the loop


def _child_main(
    conn, backend_factory, loop_kwargs: dict[str, Any], cpu: int | None, estop_flag: Any
) -> None:
    """The loop process: build backend + loop, then serve commands until told to stop."""
    if cpu is not None:
        # A core of its own, and a higher weight than the server's threads (needs root;
        # without it the loop still runs, only less protected).
        try:
            os.sched_setaffinity(0, {cpu})
        except OSError:
            pass
        try:
            os.setpriority(os.PRIO_PROCESS, 0, -10)
        except OSError:
            pass
    # The command thread and the loop thread share this process's GIL and this one CPU (on
    # another CPU the command thread, holding the GIL, gets preempted by the server's threads
    # and stalls the loop for milliseconds). A command that computes (building a controller,
    # say) holds the GIL for at most this long before the loop takes it back.
    sys.setswitchinterval(_SWITCH_INTERVAL_S)
    try:
        backend = backend_factory()
        loop = ControlLoop(backend, shared_ring=True, estop_flag=estop_flag, **loop_kwargs)
    except Exception as exc:  # noqa: BLE001 - reported to the parent
        conn.send(("fatal", f"{type(exc).__name__}: {exc}"))
        return
    params = getattr(backend, "params", None)
    conn.send(
        (
            "ready",
            {
                "shm_name": loop.ring.shm_name,
                "capacity": loop.ring.capacity,
                "n_gauges": loop.layout.n_gauges,
                "n_modal": loop.layout.n_modal,
                "params": params.to_dict() if params is not None else None,
                "n_modes": loop.model.n_modes,
                "stats_shm_name": loop.stats_shm_name,
                "rate_hz": loop.rate_hz,
            },
        )
    )
    # Everything built so far lives as long as the process: move it out of the collector's
    # sight, so that a collection triggered by a command's garbage scans only young objects
    # (a full collection over numpy/scipy/pydantic's objects holds the GIL for ~10 ms).
    gc.collect()
    gc.freeze()
    loop.start()
    try:
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):
                break  # parent gone: leave the rig safe
            req, method, args, kwargs = msg
            if method == "shutdown":
                conn.send((req, "ok", None))
                break
            try:
                if method == "replace_backend":
                    new = args[0]()
                    result = loop.replace_backend(new)
                    params = getattr(new, "params", None)
                    result["params"] = params.to_dict() if params is not None else None
                else:
                    result = getattr(loop, method)(*args, **kwargs)
                conn.send((req, "ok", result))
            except LoopCommandError as exc:
                conn.send((req, "cmd_error", (exc.code, exc.message, exc.field)))
            except Exception as exc:  # noqa: BLE001
                conn.send((req, "error", f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}"))
    finally:
        loop.shutdown()
        loop.release_shared_memory()


class LoopProcess:
    """A ControlLoop in a child process; same command API as ControlLoop.

    Parameters
    ----------
    backend_factory:
        A picklable callable returning a configured-or-not ``HardwareBackend`` (built in the
        child, e.g. ``functools.partial(hw.make_backend, "sim", clock="realtime")``).
    start_timeout_s:
        How long to wait for the child to report ready.
    isolate_cpu:
        Give the loop the last CPU to itself: the child pins itself there (and raises its
        priority where allowed), and the calling thread — and every thread it starts later,
        such as uvicorn's and viser's — is pinned to the other CPUs. Needs ≥ 2 CPUs.
    **loop_kwargs:
        Passed to ``ControlLoop`` (rate_hz, spin_s, ring_seconds, limits, controller, ...).
    """

    def __init__(
        self,
        backend_factory: Callable[[], Any],
        *,
        start_timeout_s: float = 30.0,
        isolate_cpu: bool = False,
        **loop_kwargs: Any,
    ) -> None:
        loop_kwargs.setdefault("spin_s", 1.0 / loop_kwargs.get("rate_hz", 1000.0))
        self._factory = backend_factory
        self._kwargs = loop_kwargs
        self._timeout = start_timeout_s
        self._lock = threading.Lock()
        self._proc: Any = None
        self._conn: Any = None
        self.ring: SampleRing | None = None
        self._stats: LoopStats | None = None
        self._status_cache: tuple[int, dict[str, Any]] | None = None
        self._rate_hz = float(loop_kwargs.get("rate_hz", 1000.0))
        self._dead_reason = ""
        self._request = 0
        # E-stop bypasses the pipe: the child's loop checks this flag at every cycle start.
        self._estop_flag = _CTX.Value("i", 0, lock=False)
        self._cpu: int | None = None
        cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
        if isolate_cpu and len(cpus) >= 2:
            self._cpu = cpus[-1]
        self._spawn()
        if self._cpu is not None:
            os.sched_setaffinity(0, set(cpus) - {self._cpu})

    # --- child management ----------------------------------------------------------------
    def _spawn(self) -> None:
        parent, child = _CTX.Pipe()
        proc = _CTX.Process(
            target=_child_main,
            args=(child, self._factory, self._kwargs, self._cpu, self._estop_flag),
            name="flexlab-loop",
            daemon=True,
        )
        proc.start()
        child.close()
        if not parent.poll(self._timeout):
            proc.kill()
            raise RuntimeError("the control loop process did not start in time")
        kind, info = parent.recv()
        if kind != "ready":
            proc.join(1.0)
            raise RuntimeError(f"the control loop process failed to start: {info}")
        self._proc, self._conn = proc, parent
        old = self.ring
        self.ring = SampleRing.attach(info["shm_name"], info["capacity"], self._width(info))
        if old is not None:
            old.close()
        self._status_cache = None
        old_stats, self._stats = self._stats, LoopStats.attach(info["stats_shm_name"])
        if old_stats is not None:
            old_stats.close()
        self._rate_hz = float(info["rate_hz"])
        self.layout = SampleLayout(info["n_gauges"], info["n_modal"])
        params = FlexLinkParams.from_dict(info["params"]) if info["params"] else None
        self.model = FlexLinkModel(params, info["n_modes"]) if params else FlexLinkModel()
        self._dead_reason = ""

    @staticmethod
    def _width(info: dict[str, Any]) -> int:
        return SampleLayout(info["n_gauges"], info["n_modal"]).width

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._proc.is_alive()

    def _call(self, method: str, *args: Any, timeout_s: float = 5.0, **kwargs: Any) -> Any:
        with self._lock:
            if not self.alive:
                self._dead_reason = self._dead_reason or "the control loop process died"
                raise LoopCommandError("conflict", self._dead_reason)
            self._request += 1
            req = self._request
            try:
                self._conn.send((req, method, args, kwargs))
                while True:
                    if not self._conn.poll(timeout_s):
                        raise LoopCommandError(
                            "conflict", "the control loop process did not answer"
                        )
                    got, kind, payload = self._conn.recv()
                    if got == req:
                        break  # older replies (from calls that timed out) are dropped
            except (EOFError, OSError, BrokenPipeError) as exc:
                self._dead_reason = f"the control loop process died ({exc})"
                raise LoopCommandError("conflict", self._dead_reason) from exc
            finally:
                if method not in _READ_ONLY:
                    # The command may be applied before the loop publishes the cycle's status
                    # version: the next status() must ask the child, whatever the version says.
                    self._status_cache = None
        if kind == "ok":
            return payload
        if kind == "cmd_error":
            code, message, field = payload
            raise LoopCommandError(code, message, field)
        raise RuntimeError(payload)

    # --- the ControlLoop API -------------------------------------------------------------
    def set_controller(self, name: str, gains: dict[str, Any] | None = None) -> dict[str, Any]:
        return self._call("set_controller", name, gains)

    def set_gains(self, gains: dict[str, Any]) -> dict[str, Any]:
        return self._call("set_gains", gains)

    def set_reference(self, spec: dict[str, Any]) -> dict[str, Any]:
        return self._call("set_reference", spec)

    def run(self, duration_s: float | None = None) -> dict[str, Any]:
        return self._call("run", duration_s)

    def stop(self) -> dict[str, Any]:
        return self._call("stop")

    def estop(self, timeout_s: float = 0.5) -> dict[str, Any]:
        """Always succeeds, without waiting behind other commands.

        Raises the shared e-stop flag, which the loop applies at its next cycle start, and
        waits for a sample in ESTOP. If none comes within ``timeout_s`` the child is killed
        (the device's own watchdog then zeroes the output).
        """
        if not self.alive:
            return {"mode": "ESTOP", "loop": "not running"}
        self._estop_flag.value = 1
        mode_col = self.layout.index["mode"]
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            row = self.ring.latest() if self.ring is not None else None
            if row is not None and int(row[mode_col]) == int(Mode.ESTOP):
                return {"mode": "ESTOP"}
            time.sleep(2e-4)  # bounded poll of shared memory, a fraction of a loop period
        self.kill("emergency stop: loop process unresponsive, killed")
        return {"mode": "ESTOP", "killed": True}

    def reset(self) -> dict[str, Any]:
        """FAULT/ESTOP → IDLE; starts a new loop process if the old one died."""
        if not self.alive:
            self._spawn()
            return {"mode": "IDLE", "restarted": True}
        return self._call("reset")

    def replace_backend(self, backend_factory: Callable[[], Any]) -> dict[str, Any]:
        result = self._call("replace_backend", backend_factory, timeout_s=30.0)
        self._factory = backend_factory
        if result.get("params"):
            self.model = FlexLinkModel(
                FlexLinkParams.from_dict(result["params"]), self.model.n_modes
            )
        return result

    def status(self) -> dict[str, Any]:
        if not self.alive:
            return {
                "mode": "FAULT",
                "reason": self._dead_reason or "the control loop process is not running",
                "controller": {},
                "reference": {},
                "timing": {},
                "transitions": [],
                "run": {},
                "backend": {},
                "limits": {},
            }
        # Asking the child costs its loop thread the GIL for a while; ask only when the status
        # version (commands applied + transitions, published every cycle) says it changed.
        version = self._stats.version() if self._stats is not None else -1
        cached = self._status_cache
        if cached is None or version < 0 or cached[0] != version:
            cached = (version, self._call("status", timing=False))
            self._status_cache = cached
        status = dict(cached[1])
        # Percentiles computed here, from the shared statistics, not in the loop's process.
        status["timing"] = self._stats.summary(self._rate_hz) if self._stats else {}
        latest = self.ring.latest() if self.ring is not None else None
        if latest is not None:
            status["t"] = float(latest[self.layout.index["t"]])
        return status

    def kill(self, reason: str) -> None:
        if self._proc is not None and self._proc.is_alive():
            self._proc.kill()
            self._proc.join(2.0)
        self._dead_reason = reason

    def shutdown(self) -> None:
        """Stop the child (it writes the safe command and closes the backend)."""
        if self._proc is None:
            return
        try:
            if self._proc.is_alive():
                self._call("shutdown", timeout_s=5.0)
        except Exception:  # noqa: BLE001 - fall through to kill
            pass
        self._proc.join(5.0)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(2.0)
        self._proc = None
        if self.ring is not None:
            self.ring.close()
        if self._stats is not None:
            self._stats.close()
            self._stats = None

    def __enter__(self) -> LoopProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()
