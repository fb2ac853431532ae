"""The simulation room: ``POST /api/simulate`` experiments in virtual time, off the live rig.

Owns the worker process (spawned, low priority, gone with the server) that runs one experiment
at a time on a fresh copy of the rig, the request checks (duration cap, row cap, field names)
and the queue bound (503 ``busy``). The experiment itself is one job dict in, one JSON-ready
dict out (picklable both ways).

May import: controlcore (loop, experiment), server.rig, server.metrics, server.errors.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import math
import multiprocessing
import os
import signal
import threading
import time
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np

from controlcore.loop import ControlLoop, LoopCommandError
from controlcore.simrig import SimRigConfig

from .errors import LabError
from .metrics import run_metrics

__all__ = ["Simulator", "run_simulation", "children_ignore_sigint"]

MAX_SIM_ROWS = 200_000
MAX_SIM_PENDING = 4


@contextlib.contextmanager
def children_ignore_sigint() -> Iterator[None]:
    """Processes spawned inside ignore Ctrl-C (an ignored signal survives exec).

    A terminal's Ctrl-C goes to the whole process group: the loop and simulation processes
    would die mid-cycle with a traceback while the server is still shutting down in order.
    They end when the server tells them to (or when it is gone). Main thread only; elsewhere
    this does nothing.
    """
    try:
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    except ValueError:  # not the main thread
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def run_simulation(job: dict[str, Any]) -> dict[str, Any]:
    """Run one experiment in virtual time on a fresh SimRig + ControlLoop. Picklable in/out.

    ``job``: sim (a ``sim_config``), rate_hz, controller {name, gains}, reference (spec),
    duration_s, decimate, fields. Refusals come back as ``{"error": {code, message, field}}``.
    """
    started = time.perf_counter()
    rate = float(job["rate_hz"])
    duration = float(job["duration_s"])
    try:
        rig = SimRigConfig.parse(job["sim"]).build(rate, "virtual")
        loop = ControlLoop(rig, rate_hz=rate, virtual_time=True, ring_seconds=duration + 1.0)
        ctrl = job["controller"]
        loop.set_controller(ctrl["name"], ctrl.get("gains") or {})
        loop.set_reference(job["reference"])
        loop.run(duration)
        loop.run_for(duration + 2.0 / rate)
    except LoopCommandError as exc:
        return {"error": {"code": exc.code, "message": exc.message, "field": exc.field}}
    except ValueError as exc:
        return {"error": {"code": "invalid", "message": str(exc), "field": None}}
    info = loop.run_info()
    start = int(info["start_seq"])
    end = info["end_seq"] if info["end_seq"] is not None else loop.ring.seq
    # The run's own cycles: from its first to the last one still RUNNING (the end row, the
    # first cycle after the run, is left out; transitions say how the run ended).
    rows, _ = loop.ring.read_since(start, max_rows=int(end) - start)
    status = loop.status()
    names = list(loop.layout.names)
    metrics = run_metrics(names, rows, status["reference"])
    keep = job.get("fields") or names
    rows = rows[:: int(job.get("decimate", 1))]
    signals: dict[str, list[float | None]] = {}
    for name in keep:
        column = rows[:, names.index(name)]
        if np.isfinite(column).all():
            signals[name] = column.tolist()
        else:
            signals[name] = [v if math.isfinite(v) else None for v in column.tolist()]
    loop.shutdown()
    return {
        "duration_s": duration,
        "rate_hz": rate,
        "decimate": int(job.get("decimate", 1)),
        "fields": keep,
        "signals": signals,
        "mode": status["mode"],
        "reason": status["reason"],
        "transitions": status["transitions"],
        "metrics": metrics,
        "controller": status["controller"],
        "reference": status["reference"],
        "model": job["sim"],
        "wall_time_s": time.perf_counter() - started,
    }


def _worker_init() -> None:
    """Simulation worker: below the server (and the loop) in the scheduler's eyes, and gone
    as soon as the server process is (a pool worker would otherwise wait for work for ever
    after its parent was killed)."""
    try:
        os.nice(10)
    except OSError:
        pass
    parent = multiprocessing.parent_process()
    if parent is not None:

        def _exit_with_parent() -> None:
            parent.join()
            os._exit(0)

        threading.Thread(target=_exit_with_parent, name="parent-watch", daemon=True).start()


def _warm() -> bool:
    return True


class Simulator:
    """Runs ``run_simulation`` in one spawned worker process (or in-process), bounded."""

    def __init__(
        self, *, in_process: bool, timeout_s: float, max_duration_s: float, rate_hz: float
    ) -> None:
        self.in_process = in_process
        self.timeout_s = timeout_s
        self.max_duration_s = max_duration_s
        self.rate_hz = rate_hz
        self._pool: concurrent.futures.ProcessPoolExecutor | None = None
        self._lock = threading.Lock()
        self._pending = 0

    def job(
        self,
        request: dict[str, Any],
        *,
        fields: Sequence[str],
        sim_config: dict[str, Any],
        controller: dict[str, Any],
        reference: dict[str, Any],
    ) -> dict[str, Any]:
        """Check a simulate request and make it a job (defaults: the live settings)."""
        duration = float(request["duration_s"])
        if duration > self.max_duration_s:
            raise LabError(
                422,
                "invalid",
                f"duration_s must be <= {self.max_duration_s:g} s on this server",
                "duration_s",
            )
        decimate = int(request.get("decimate") or 1)
        n_rows = duration * self.rate_hz / decimate
        if n_rows > MAX_SIM_ROWS:
            raise LabError(
                422,
                "invalid",
                f"{n_rows:.0f} samples requested; at most {MAX_SIM_ROWS}: raise decimate",
                "decimate",
            )
        wanted = request.get("fields")
        for k, name in enumerate(wanted or ()):
            if name not in fields:
                raise LabError(
                    422, "invalid", f"unknown field {name!r}; choose from {list(fields)}",
                    f"fields.{k}",
                )  # fmt: skip
        return {
            "sim": sim_config,
            "rate_hz": self.rate_hz,
            "controller": request.get("controller") or controller,
            "reference": request.get("reference") or reference,
            "duration_s": duration,
            "decimate": decimate,
            "fields": wanted,
        }

    def _executor(self) -> concurrent.futures.ProcessPoolExecutor:
        if self._pool is None:
            self._pool = concurrent.futures.ProcessPoolExecutor(
                max_workers=1,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=_worker_init,
            )
        return self._pool

    def prewarm(self) -> None:
        """Start the worker process now, so the first request does not wait for its imports."""
        if self.in_process:
            return
        with self._lock, children_ignore_sigint():
            self._executor().submit(_warm)

    def run(self, job: dict[str, Any]) -> dict[str, Any]:
        with self._lock:
            if self._pending >= MAX_SIM_PENDING:
                raise LabError(503, "busy", "too many simulations queued; try again shortly")
            self._pending += 1
        try:
            if self.in_process:
                result = run_simulation(job)
            else:
                with self._lock, children_ignore_sigint():
                    future = self._executor().submit(run_simulation, job)
                try:
                    result = future.result(timeout=self.timeout_s)
                except concurrent.futures.TimeoutError as exc:
                    self._kill()
                    raise LabError(
                        503, "timeout", f"simulation took over {self.timeout_s:g} s"
                    ) from exc
                except concurrent.futures.process.BrokenProcessPool as exc:
                    self._kill()
                    raise LabError(503, "unavailable", "the simulation worker died") from exc
        finally:
            with self._lock:
                self._pending -= 1
        if "error" in result:
            err = result["error"]
            raise LoopCommandError(err["code"], err["message"], err["field"])
        return result

    def _kill(self) -> None:
        with self._lock:
            pool, self._pool = self._pool, None
        if pool is None:
            return
        # A running task cannot be cancelled: end the worker processes (we started them).
        # ProcessPoolExecutor has no public handle on them: the multiprocessing children of
        # this process that it started are the pool's.
        workers = [p for p in multiprocessing.active_children() if p.name.startswith("Spawn")]
        pool.shutdown(wait=False, cancel_futures=True)
        for proc in workers:
            proc.terminate()
        for proc in workers:
            proc.join(2.0)

    def close(self) -> None:
        """End the worker at once: it holds nothing worth waiting for (a low-priority worker
        still importing on a busy machine could otherwise hold up shutdown for seconds)."""
        self._kill()
