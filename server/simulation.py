"""The simulation room: ``POST /api/simulate`` experiments in virtual time, off the live rig.

Owns the worker process (spawned, low priority, gone with the server) that runs one experiment
at a time, the request checks (duration cap, row cap, field names) and the queue bound (503
``busy``). The experiment itself is ``controlcore.experiment.run_experiment`` — the one
pipeline, also behind ``flexlab simulate`` — on an ``ExperimentSpec`` made from the request
by :func:`experiment_spec` (job: spec JSON in, ``SimulateOut`` JSON out, picklable).

May import: controlcore (experiment, simrig, signals, loop errors), server.rig, server.errors.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import multiprocessing
import os
import signal
import threading
import time
from collections.abc import Iterator, Sequence
from typing import Any

from pydantic import ValidationError

from controlcore.experiment import ExperimentSpec, RunResult, run_experiment
from controlcore.loop import LoopCommandError
from controlcore.signals import SampleSchema
from controlcore.simrig import SimRigConfig

from .errors import LabError
from .rig import rig_config_update

__all__ = [
    "Simulator",
    "run_simulation",
    "experiment_spec",
    "simulate_out",
    "children_ignore_sigint",
]

_SCHEMA_NAMES = frozenset(SampleSchema().names)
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


def experiment_spec(
    request: dict[str, Any],
    *,
    rig: SimRigConfig,
    controller: dict[str, Any],
    reference: dict[str, Any],
    rate_hz: float,
) -> ExperimentSpec:
    """The experiment a simulate request (the ``POST /api/simulate`` body) asks for.

    ``rig`` with the request's ``model`` changes; omitted controller/reference take the given
    defaults. The CLI's ``flexlab simulate --spec`` and the API both come through here.
    """
    changes = request.get("model") or {}
    config = rig_config_update(rig, changes, field_prefix="model.") if changes else rig
    try:
        return ExperimentSpec(
            controller=request.get("controller") or controller,
            reference=request.get("reference") or reference,
            duration_s=float(request["duration_s"]),
            rate_hz=rate_hz,
            rig=config,
        )
    except ValidationError as exc:
        first = exc.errors()[0]
        field = ".".join(str(p) for p in first["loc"]) or None
        raise LabError(422, "invalid", f"{field}: {first['msg']}", field) from exc


def simulate_out(
    result: RunResult, *, decimate: int, fields: Sequence[str] | None, wall_time_s: float
) -> dict[str, Any]:
    """The ``SimulateOut`` body of a run (``t`` and the sample columns unless ``fields``)."""
    # Default: t and the sample columns (the simulator's true_* signals when asked for).
    names = list(fields) if fields else ["t", *(n for n in result.names if n in _SCHEMA_NAMES)]
    body = result.to_json(fields=[n for n in names if n != "t"], decimate=decimate)
    signals = {"t": body["t"], **body["signals"]} if "t" in names else body["signals"]
    meta = result.meta
    return {
        "duration_s": float(meta["duration_s"]),
        "rate_hz": float(meta["rate_hz"]),
        "decimate": decimate,
        "fields": names,
        "signals": {n: signals[n] for n in names},
        "units": {"t": "s", **body["units"]},
        "mode": meta.get("mode", ""),
        "reason": meta.get("reason", ""),
        "transitions": body["transitions"],
        "metrics": body["metrics"],
        "controller": body["meta"].get("controller", {}),
        "reference": body["meta"].get("reference", {}),
        "model": body["meta"].get("rig", {}),
        "wall_time_s": wall_time_s,
    }


def run_simulation(job: dict[str, Any]) -> dict[str, Any]:
    """One experiment through ``controlcore.experiment.run_experiment`` (the loop engine: the
    real ControlLoop on a fresh SimRig in virtual time). Picklable in and out.

    ``job``: spec (ExperimentSpec JSON), decimate, fields. Refusals come back as
    ``{"error": {code, message, field}}``.
    """
    started = time.perf_counter()
    try:
        result = run_experiment(job["spec"])
        return simulate_out(
            result,
            decimate=int(job.get("decimate", 1)),
            fields=job.get("fields"),
            wall_time_s=time.perf_counter() - started,
        )
    except LoopCommandError as exc:
        return {"error": {"code": exc.code, "message": exc.message, "field": exc.field}}
    except ValidationError as exc:
        first = exc.errors()[0]
        field = ".".join(str(p) for p in first["loc"]) or None
        return {"error": {"code": "invalid", "message": f"{field}: {first['msg']}", "field": field}}
    except (ValueError, KeyError) as exc:
        return {"error": {"code": "invalid", "message": str(exc), "field": None}}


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
        rig: SimRigConfig,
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
            if name not in fields and not name.startswith("true_"):
                raise LabError(
                    422, "invalid", f"unknown field {name!r}; choose from {list(fields)}",
                    f"fields.{k}",
                )  # fmt: skip
        spec = experiment_spec(
            request, rig=rig, controller=controller, reference=reference, rate_hz=self.rate_hz
        )
        return {"spec": spec.model_dump(mode="json"), "decimate": decimate, "fields": wanted}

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
