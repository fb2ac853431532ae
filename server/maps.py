"""The gain-map service behind ``/api/maps``: bounded, cancellable jobs in a worker process.

A job computes ``controlcore.maps.gain_map`` for one controller over two of its gains, on a
copy of the lab's simulated rig (its truth model and delay; on hardware, the default sim rig),
at the loop's rate. Each runs in a spawned worker process at lower priority, so its seconds
of numpy never hold the server's interpreter; jobs run one at a time in submission order.

Bounds: each axis 2..128 points; ``duration_s`` ≤ 10 s and points × duration ≤ 128 × 128 × 3 s;
one queued or running job per client
(the client is the ``X-Client-Id`` header if sent, else the bearer token, else the remote
address); the last 16 finished jobs are kept. ``cancel`` stops a queued job at once and a
running one within a progress tick (the worker polls a flag; it is killed after 2 s anyway).

Outputs: ``view()`` (status, progress, and the map when done), ``png(metric)`` (heatmap with
contours, the stability boundary |λ| = 1 and the FAULT region), ``csv()``, ``npz()``.
"""

from __future__ import annotations

import io
import logging
import multiprocessing as mp
import os
import queue as queue_mod
import threading
import time
import uuid
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import LogNorm, Normalize
from matplotlib.figure import Figure
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from controlcore.batch import BatchUnsupported, check_supported
from controlcore.controllers.choice import ControllerChoice
from controlcore.experiment import ExperimentSpec
from controlcore.maps import MAP_METRICS, MAX_POINTS_PER_AXIS, GainMap, MapCancelled, gain_map
from controlcore.references import ReferenceSpec, StepSpec
from controlcore.simrig import SimRigConfig

from .errors import LabError

__all__ = ["MapRequest", "MapService", "AxisSpec", "map_figure", "MAX_DURATION_S"]

log = logging.getLogger("flexlab.maps")
_CTX = mp.get_context("spawn")
MAX_DURATION_S = 10.0
#: Work bound of one map: points × seconds per point (128 × 128 points of a 3 s step; about
#: 10 s of the batch engine on this 2-core machine, plus the delay margins).
MAX_POINT_SECONDS = 128 * 128 * 3.0
_KEEP_JOBS = 16
_KILL_AFTER_S = 2.0


class AxisSpec(BaseModel):
    """One swept gain: ``gain`` from ``lo`` to ``hi`` in ``n`` points (log-spaced if ``log``)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    gain: str = Field(min_length=1, max_length=64, description="gain name, e.g. kp")
    lo: float = Field(description="first value (SI, the gain's unit)")
    hi: float = Field(description="last value (SI)")
    n: int = Field(32, ge=2, le=MAX_POINTS_PER_AXIS, description="points on this axis")
    log: bool = Field(False, description="log-spaced (lo > 0)")


class MapRequest(BaseModel):
    """A gain map: controller (its other gains fixed), reference, duration, two axes."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    controller: ControllerChoice
    reference: ReferenceSpec = Field(
        default_factory=lambda: StepSpec(amplitude=1.0),
        description="the reference each point runs (default: a 1 rad step)",
    )
    duration_s: float = Field(3.0, gt=0.0, le=MAX_DURATION_S, description="[s] per point")
    x: AxisSpec
    y: AxisSpec
    delay_margin: bool = Field(True, description="compute the delay margin per point")


@dataclass
class Job:
    id: str
    client: str
    request: MapRequest
    spec: ExperimentSpec
    status: Literal["queued", "running", "done", "failed", "cancelled"] = "queued"
    progress: float = 0.0
    result: GainMap | None = None
    error: dict[str, Any] | None = None
    created: float = field(default_factory=time.time)
    seconds: float | None = None
    cancel: Any = None  # mp.Event, made when the job starts

    def view(self, with_result: bool = True) -> dict[str, Any]:
        out: dict[str, Any] = {
            "id": self.id,
            "status": self.status,
            "progress": round(self.progress, 4),
            "request": self.request.model_dump(mode="json"),
            "seconds": self.seconds,
        }
        if self.error is not None:
            out["error"] = self.error
        if with_result and self.result is not None:
            out["result"] = self.result.to_dict()
        return out


def _axis_error(exc: ValidationError, axis: str, end: str) -> LabError:
    first = exc.errors()[0]
    return LabError(422, "invalid", f"{axis}.{end}: {first['msg']}", f"{axis}.{end}")


class MapService:
    """Map jobs of one server."""

    def __init__(self, lab: Any) -> None:
        self.lab = lab
        self._jobs: OrderedDict[str, Job] = OrderedDict()
        self._lock = threading.Lock()
        self._pending: queue_mod.Queue[Job | None] = queue_mod.Queue()
        self._thread = threading.Thread(target=self._serve, name="maps", daemon=True)
        self._thread.start()

    # -- requests
    def submit(self, request: MapRequest, client: str) -> dict[str, Any]:
        spec = self._spec(request)
        with self._lock:
            busy = [j for j in self._jobs.values()
                    if j.client == client and j.status in ("queued", "running")]  # fmt: skip
            if busy:
                raise LabError(409, "conflict", f"this client's map {busy[0].id} is still "
                               f"{busy[0].status}: wait for it or DELETE it", "id",
                               job=busy[0].id)  # fmt: skip
            job = Job(id=uuid.uuid4().hex[:12], client=client, request=request, spec=spec)
            self._jobs[job.id] = job
            finished = [k for k, j in self._jobs.items() if j.status not in ("queued", "running")]
            for k in finished[: max(0, len(finished) - _KEEP_JOBS)]:
                del self._jobs[k]
        self._pending.put(job)
        return job.view()

    def get(self, job_id: str) -> Job:
        with self._lock:
            job = self._jobs.get(job_id)
        if job is None:
            raise LabError(404, "not_found", f"no map job {job_id!r}", "id")
        return job

    def done(self, job_id: str) -> GainMap:
        job = self.get(job_id)
        if job.status != "done" or job.result is None:
            raise LabError(409, "conflict", f"map {job_id} is {job.status}, not done", "id")
        return job.result

    def cancel(self, job_id: str) -> dict[str, Any]:
        job = self.get(job_id)
        with self._lock:
            if job.status == "queued":
                job.status = "cancelled"
            elif job.status == "running" and job.cancel is not None:
                job.cancel.set()
        return job.view(with_result=False)

    def close(self) -> None:
        for job in list(self._jobs.values()):
            if job.status in ("queued", "running"):
                self.cancel(job.id)
        self._pending.put(None)

    # -- internals
    def _spec(self, r: MapRequest) -> ExperimentSpec:
        """The experiment every point runs, checked now (422 naming the field), not in the job."""
        cls = r.controller.controller_class
        numeric = sorted(k for k, f in cls.Gains.model_fields.items()
                         if f.annotation in (float, int))  # fmt: skip
        for name, ax in (("x", r.x), ("y", r.y)):
            if ax.gain not in numeric:
                raise LabError(422, "invalid", f"{name}.gain: {ax.gain!r} is not a numeric gain "
                               f"of {r.controller.name}; choose from {numeric}",
                               f"{name}.gain")  # fmt: skip
            if not ax.lo < ax.hi:
                raise LabError(422, "invalid", f"{name}: lo must be below hi", f"{name}.hi")
            if ax.log and ax.lo <= 0:
                raise LabError(422, "invalid", f"{name}.lo: a log axis needs lo > 0",
                               f"{name}.lo")  # fmt: skip
            for end in ("lo", "hi"):
                try:
                    cls.Gains.model_validate({**r.controller.gains, ax.gain: getattr(ax, end)})
                except ValidationError as exc:
                    raise _axis_error(exc, name, end) from exc
        if r.x.gain == r.y.gain:
            raise LabError(422, "invalid", "y.gain: x and y sweep the same gain", "y.gain")
        work = r.x.n * r.y.n * r.duration_s
        if work > MAX_POINT_SECONDS:
            raise LabError(422, "invalid", f"duration_s: {r.x.n} × {r.y.n} points of "
                           f"{r.duration_s:g} s exceed the bound of {MAX_POINT_SECONDS:g} "
                           "point-seconds per map: fewer points or a shorter run",
                           "duration_s")  # fmt: skip
        rig: SimRigConfig = self.lab.rig.sim_config or SimRigConfig()
        try:
            spec = ExperimentSpec(controller=r.controller, reference=r.reference,
                                  duration_s=r.duration_s, rate_hz=self.lab.rate_hz, rig=rig)
            # refusals of the batch engine (a law it does not model) surface here, as 422
            check_supported(r.controller.name, r.controller.resolved_gains())
        except BatchUnsupported as exc:
            raise LabError(422, "unsupported", str(exc), exc.field) from exc
        return spec

    def _serve(self) -> None:
        while True:
            job = self._pending.get()
            if job is None:
                return
            if job.status != "queued":
                continue
            try:
                self._run(job)
            except Exception as exc:  # noqa: BLE001 - a job's failure is its own
                log.exception("map job %s failed", job.id)
                job.status = "failed"
                job.error = {"code": "failed", "message": f"{type(exc).__name__}: {exc}"}

    def _run(self, job: Job) -> None:
        out: Any = _CTX.Queue()
        job.cancel = _CTX.Event()
        with self._lock:
            if job.status != "queued":
                return
            job.status = "running"
        t0 = time.monotonic()
        proc = _CTX.Process(target=_worker, args=(job.spec.model_dump(mode="json"),
                                                  job.request.model_dump(mode="json"), out,
                                                  job.cancel), daemon=True)  # fmt: skip
        proc.start()
        cancel_seen: float | None = None
        try:
            while True:
                try:
                    kind, payload = out.get(timeout=0.1)
                except queue_mod.Empty:
                    if job.cancel.is_set():
                        cancel_seen = cancel_seen or time.monotonic()
                        if time.monotonic() - cancel_seen > _KILL_AFTER_S:
                            proc.kill()
                            job.status = "cancelled"
                            return
                    if not proc.is_alive():
                        raise RuntimeError(f"the map worker exited ({proc.exitcode})") from None
                    continue
                if kind == "progress":
                    job.progress = float(payload)
                elif kind == "done":
                    job.result = payload
                    job.progress = 1.0
                    job.status = "done"
                    return
                elif kind == "cancelled":
                    job.status = "cancelled"
                    return
                else:
                    job.status = "failed"
                    job.error = payload
                    return
        finally:
            job.seconds = round(time.monotonic() - t0, 3)
            proc.join(timeout=5.0)
            if proc.is_alive():
                proc.kill()


def _worker(spec: dict[str, Any], request: dict[str, Any], out: Any, cancel: Any) -> None:
    """The worker process: one map, progress on ``out`` about every 5 %."""
    try:
        os.nice(5)  # below the server (and far below the control loop)
    except OSError:
        pass
    r = MapRequest.model_validate(request)
    last = [-1.0]

    def progress(f: float) -> None:
        if f - last[0] >= 0.02 or f >= 1.0:
            last[0] = f
            out.put(("progress", f))

    try:
        m = gain_map(
            spec, (r.x.gain, r.x.lo, r.x.hi, r.x.n), (r.y.gain, r.y.lo, r.y.hi, r.y.n),
            log=(r.x.log, r.y.log), progress=progress, delay_margin=r.delay_margin,
            cancelled=cancel.is_set,
        )  # fmt: skip
        out.put(("done", m))
    except MapCancelled:
        out.put(("cancelled", None))
    except Exception as exc:  # noqa: BLE001 - reported to the job
        out.put(("failed", {"code": "failed", "message": f"{type(exc).__name__}: {exc}"}))


# --- figure -------------------------------------------------------------------------------
def map_figure(m: GainMap, metric: str) -> bytes:
    """PNG: ``metric`` as a heatmap with contours, the stability boundary and FAULT points."""
    if metric not in m.metrics:
        raise LabError(422, "invalid", f"metric: unknown {metric!r}; choose from "
                       f"{sorted(m.metrics)}", "metric")  # fmt: skip
    z = np.array(m.metrics[metric], dtype=float)
    fault = np.array([[v == "FAULT" for v in row] for row in m.mode])
    fig = Figure(figsize=(7.0, 5.2))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    finite = np.isfinite(z)
    shown = np.where(finite & ~fault, z, np.nan)
    ok = shown[np.isfinite(shown)]
    lo, hi = (float(ok.min()), float(ok.max())) if ok.size else (0.0, 1.0)
    norm = (LogNorm(max(lo, hi * 1e-6), hi) if metric.endswith("_s") and lo > 0 and hi > 10 * lo
            else Normalize(lo, hi if hi > lo else lo + 1.0))  # fmt: skip
    mesh = ax.pcolormesh(m.xs, m.ys, np.ma.masked_invalid(shown), norm=norm, cmap="viridis",
                         shading="nearest")  # fmt: skip
    unit = MAP_METRICS.get(metric, ("", ""))[0]
    fig.colorbar(mesh, ax=ax, label=f"{metric} [{unit}]" if unit else metric)
    if ok.size > 3 and np.ptp(ok) > 0:
        try:
            cs = ax.contour(m.xs, m.ys, np.ma.masked_invalid(shown), levels=6, colors="white",
                            linewidths=0.6, norm=norm)  # fmt: skip
            ax.clabel(cs, fontsize=7, fmt="%.3g")
        except ValueError:  # too few finite points for a contour
            pass
    rho = np.array(m.metrics["spectral_radius"], dtype=float)
    if np.nanmin(rho) < 1.0 < np.nanmax(rho):
        ax.contour(m.xs, m.ys, rho, levels=[1.0], colors="red", linewidths=2.0)
    if fault.any():
        gx, gy = np.meshgrid(m.xs, m.ys)
        ax.scatter(gx[fault], gy[fault], marker="x", s=12, c="black", linewidths=0.8)
    ax.set_xlabel(m.x.name)
    ax.set_ylabel(m.y.name)
    if m.x.log:
        ax.set_xscale("log")
    if m.y.log:
        ax.set_yscale("log")
    name = m.meta.get("controller", {}).get("name", "")
    ax.set_title(f"{name}: {metric}  (red: |λ| = 1 stability boundary, x: FAULT, "
                 "white: no value, e.g. never settled)", fontsize=8)  # fmt: skip
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    return buf.getvalue()

