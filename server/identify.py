"""The identification service behind ``/api/identify``: jobs, a worker process, adopt.

A job runs ``controlcore.identification`` (excitation → FRF → modal fit → comparison) in a
spawned worker process at lower priority, so neither its minute of virtual time nor its fit
ever holds the server's interpreter or competes with the control loop. Jobs run one at a time
in submission order; ``GET`` reads their progress (0..1) and, when done, the result.

- ``rig="sim"`` (default): a copy of the simulated rig (the live rig's configuration, with the
  request's ``model`` changes), never the live one.
- ``rig="live"``: the operator (lease holder) runs the experiment on the rig itself: the weak
  joint PD and the multisine reference are loaded, one recorded run of the experiment's length,
  then the previous controller and reference are restored; the recorded run is analysed.

``adopt`` fits rig parameters to a finished job's modes (``identification.adopt``), recomputes
the margins of the default laws designed on them (on the sim rig's truth; on hardware, on the
adopted model), and, where the server's model API takes a ``design`` model, makes it the
design model.
"""

from __future__ import annotations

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
from pydantic import BaseModel, ConfigDict, Field

from controlcore.analysis import json_ready
from controlcore.experiment import RunResult
from controlcore.identification import (
    Z95,
    Excitation,
    ExcitationConfig,
    IdentificationError,
    Mode,
    analyse_run,
    design_excitation,
    identify,
)
from controlcore.identification.adopt import DEFAULT_LAWS, FIT_FIELDS, fit_params, redesign
from controlcore.model import FlexLinkModel
from controlcore.params import FlexLinkParams
from controlcore.simrig import SimRigConfig, SimRigConfigError

from .errors import LabError
from .run_data import open_run, run_dir
from .schemas import ModelUpdate

__all__ = ["IdentifyRequest", "AdoptRequest", "IdentifyService", "JOB_TIMEOUT_S"]

log = logging.getLogger("flexlab.identify")
_CTX = mp.get_context("spawn")
#: A job's worker is given this long (wall time) before it is stopped [s].
JOB_TIMEOUT_S = 900.0
_KEEP_JOBS = 16
_MAX_ACTIVE = 2  # jobs running or waiting at once


class IdentifyRequest(BaseModel):
    """``POST /api/identify``."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    excitation: ExcitationConfig = Field(default_factory=ExcitationConfig)
    rig: Literal["sim", "live"] = Field("sim", description="a sim copy, or the rig (lease)")
    model: dict[str, Any] | None = Field(
        None, description="changes to the sim copy's rig fields (as PUT /api/model)"
    )
    seed: int | None = Field(None, ge=0, description="noise seed of the sim copy")
    n_modes: int = Field(3, ge=1, le=4, description="modes fitted in the band")


class AdoptRequest(BaseModel):
    """``POST /api/identify/{id}/adopt``."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    fields: list[Literal["hub_inertia", "youngs_modulus", "payload_mass"]] = (
        Field(
            default_factory=lambda: ["hub_inertia", "youngs_modulus", "payload_mass"],
            min_length=1,
            max_length=3,
            description=f"rig fields fitted to the modes ({', '.join(FIT_FIELDS)})",
        )
    )
    laws: list[str] = Field(
        default_factory=lambda: list(DEFAULT_LAWS), min_length=1, max_length=8,
        description="laws redesigned on the adopted model (their margins recomputed)",
    )  # fmt: skip
    apply: bool = Field(True, description="make it the design model where the server can")


@dataclass
class Job:
    id: str
    request: IdentifyRequest
    operator: str | None
    status: str = "queued"  # queued, running, done, failed
    progress: float = 0.0
    stage: str = "queued"
    created: float = field(default_factory=time.time)
    result: dict[str, Any] | None = None
    error: dict[str, Any] | None = None
    adopted: dict[str, Any] | None = None

    def view(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "status": self.status,
            "stage": self.stage,
            "progress": self.progress,
            "rig": self.request.rig,
            "request": self.request.model_dump(mode="json"),
            "result": self.result,
            "error": self.error,
            "adopted": self.adopted,
        }


# --- the worker process ---------------------------------------------------------------------
def _process_main(task: dict[str, Any], out: Any) -> None:
    """The spawned process: at lower priority (it must not compete with the loop), one task."""
    try:
        os.nice(10)
    except OSError:
        pass
    worker(task, out)


def worker(task: dict[str, Any], out: Any) -> None:
    """One task; puts ("progress", f) messages, then ("result", dict) or ("error", dict)."""
    try:
        if task["kind"] == "identify":
            design = FlexLinkModel(FlexLinkParams.from_dict(task["design"]), 3)
            ident = identify(
                ExcitationConfig.model_validate(task["excitation"]),
                SimRigConfig.model_validate(task["rig"]),
                seed=task["seed"],
                design=design,
                n_modes=task["n_modes"],
                progress=lambda f: out.put(("progress", 0.9 * f)),
            )
            out.put(("result", json_ready(ident.to_dict())))
        elif task["kind"] == "analyse":
            cols = {k: np.asarray(v, dtype=float) for k, v in task["columns"].items()}
            run = RunResult(t=cols.pop("t"), signals=cols, info={}, meta=task["meta"])
            cfg = ExcitationConfig.model_validate(task["excitation"])
            design = FlexLinkModel(FlexLinkParams.from_dict(task["design"]), 3)
            exc = design_excitation(cfg, FlexLinkModel(design.params, 5))
            ident = analyse_run(
                run, exc, design=design, rig_params=design.params,
                delay_s=task["delay_s"], n_modes=task["n_modes"],
            )  # fmt: skip
            out.put(("result", json_ready(ident.to_dict())))
        elif task["kind"] == "adopt":
            out.put(("result", json_ready(_adopt(task))))
        else:
            raise ValueError(f"unknown task {task['kind']!r}")
    except IdentificationError as exc:
        out.put(("error", {"code": "conflict", "message": str(exc), "field": None}))
    except Exception as exc:  # noqa: BLE001 - reported to the job, never raised in the server
        out.put(("error", {"code": "failed", "message": f"{type(exc).__name__}: {exc}",
                           "field": None}))  # fmt: skip


def _adopt(task: dict[str, Any]) -> dict[str, Any]:
    modes = [
        Mode(omega_rad_s=m["omega_rad_s"], omega_std=m["omega_pm95"] / Z95, zeta=m["zeta"],
             zeta_std=m["zeta_pm95"] / Z95, residues={}, residue_abs_std={})
        for m in task["modes"]
    ]  # fmt: skip
    base = FlexLinkParams.from_dict(task["design"])
    adopted = fit_params(modes, base, task["fields"])
    truth = task.get("truth")
    plant = (
        FlexLinkModel(FlexLinkParams.from_dict(truth), task["truth_modes"])
        if truth is not None
        else FlexLinkModel(adopted.params, 5)
    )
    kw = {"laws": task["laws"], "rate_hz": task["rate_hz"], "delay_s": task["delay_s"]}
    return {
        "adopted": adopted.to_dict(),
        "margins_plant": "sim rig truth" if truth is not None else "adopted model (5 modes)",
        "margins_before": redesign(base, plant, **kw),
        "margins_after": redesign(adopted.params, plant, **kw),
    }


def run_task(task: dict[str, Any], progress: Any = None, timeout_s: float = JOB_TIMEOUT_S) -> Any:
    """Run one task in a spawned worker; its result, or LabError with its error."""
    out = _CTX.Queue()
    proc = _CTX.Process(target=_process_main, args=(task, out), daemon=True)
    proc.start()
    deadline = time.monotonic() + timeout_s
    try:
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise LabError(503, "timeout", f"identification worker ran over {timeout_s:g} s")
            try:
                kind, payload = out.get(timeout=min(remaining, 0.5))
            except queue_mod.Empty:
                if not proc.is_alive() and out.empty():
                    raise LabError(503, "failed", "identification worker died") from None
                continue
            if kind == "progress":
                if progress is not None:
                    progress(float(payload))
            elif kind == "result":
                return payload
            else:
                status = 409 if payload["code"] == "conflict" else 500
                raise LabError(status, payload["code"], payload["message"], payload["field"])
    finally:
        if proc.is_alive():
            proc.join(timeout=2.0)
        if proc.is_alive():
            proc.terminate()
            proc.join(timeout=2.0)
        out.close()


# --- the service ----------------------------------------------------------------------------
class IdentifyService:
    """Jobs of one server (kept: the last 16)."""

    def __init__(self, lab: Any) -> None:
        self.lab = lab
        self._jobs: OrderedDict[str, Job] = OrderedDict()
        self._lock = threading.Lock()
        self._pending: queue_mod.Queue[Job | None] = queue_mod.Queue()
        self._thread = threading.Thread(target=self._serve, name="identify", daemon=True)
        self._thread.start()

    # -- requests
    def submit(self, request: IdentifyRequest, operator: str | None) -> dict[str, Any]:
        if request.rig == "sim":
            self._sim_rig(request)  # refuse a bad model change now (422), not in the job
        else:
            limit = float(self.lab.settings.run_max_s)
            if request.excitation.duration_s + 0.2 > limit:  # the run lasts 0.2 s longer
                raise LabError(422, "invalid", f"the experiment lasts "
                               f"{request.excitation.duration_s:g} s; runs are limited to "
                               f"{limit:g} s", "excitation.periods")  # fmt: skip
        job = Job(id=uuid.uuid4().hex[:12], request=request, operator=operator)
        with self._lock:
            busy = sum(j.status in ("queued", "running") for j in self._jobs.values())
            if busy >= _MAX_ACTIVE:
                # A job is seconds of a core: a bounded queue keeps a burst of requests from
                # queueing minutes of work.
                raise LabError(409, "busy", f"{busy} identification jobs are running or "
                               "waiting; try again when one is done")  # fmt: skip
            self._jobs[job.id] = job
            while len(self._jobs) > _KEEP_JOBS:
                oldest = next(iter(self._jobs))
                if self._jobs[oldest].status in ("queued", "running"):
                    break
                del self._jobs[oldest]
        self._pending.put(job)
        return job.view()

    def get(self, job_id: str) -> dict[str, Any]:
        return self._job(job_id).view()

    def adopt(self, job_id: str, request: AdoptRequest) -> dict[str, Any]:
        job = self._job(job_id)
        if job.status != "done" or job.result is None:
            raise LabError(409, "conflict", f"job {job_id} is {job.status}, not done", "id")
        n_fields = len(request.fields)
        modes = job.result["fit"]["modes"]
        if n_fields > len(modes):
            raise LabError(422, "invalid", f"{n_fields} fields need {n_fields} modes", "fields")
        unknown = [law for law in request.laws if law not in DEFAULT_LAWS]
        if unknown:
            raise LabError(422, "invalid", f"unknown law(s) {unknown}", "laws")
        rig = self.lab.rig.sim_config if job.request.rig == "live" else self._sim_rig(job.request)
        status = self.lab.status.get()
        delay = float(status["backend"].get("transport_delay_s", 0.0) or 0.0)
        task = {
            "kind": "adopt",
            "modes": modes,
            "design": job.result["design_params"],
            "fields": list(request.fields),
            "laws": list(request.laws),
            "rate_hz": self.lab.rate_hz,
            "delay_s": delay,
            "truth": None if rig is None else rig.params,
            "truth_modes": None if rig is None else rig.n_modes,
        }
        found = run_task(task, timeout_s=300.0)
        found["applied"] = False
        if request.apply:
            found.update(self._apply(found["adopted"]["params"]))
        job.adopted = found
        return {"id": job.id, **found}

    def close(self) -> None:
        self._pending.put(None)

    # -- internals
    def _job(self, job_id: str) -> Job:
        with self._lock:
            job = self._jobs.get(job_id)
        if job is None:
            raise LabError(404, "not_found", f"no identification job {job_id!r}", "id")
        return job

    def _sim_rig(self, request: IdentifyRequest) -> SimRigConfig:
        base = self.lab.rig.sim_config or SimRigConfig()
        try:
            rig = base.updated(request.model or {})
        except SimRigConfigError as exc:
            field_name = f"model.{exc.field}" if exc.field else "model"
            raise LabError(422, "invalid", str(exc), field_name) from exc
        except (TypeError, ValueError, KeyError, AttributeError) as exc:  # a wrong shape
            raise LabError(422, "invalid", f"model: {exc}", "model") from exc
        return rig if request.seed is None else rig.updated({"seed": request.seed})

    def _design(self) -> dict[str, Any]:
        return self.lab.loop.model.params.to_dict()

    def _apply(self, params: dict[str, Any]) -> dict[str, Any]:
        """Make ``params`` the design model if this server's model API can take one."""
        if "design" not in ModelUpdate.model_fields:
            return {"applied": False, "note": "this server's PUT /api/model has no design model"}
        self.lab.set_model({"design": params})
        return {"applied": True}

    def _serve(self) -> None:
        while True:
            job = self._pending.get()
            if job is None:
                return
            job.status, job.stage = "running", "excitation"

            def progress(f: float, job: Job = job) -> None:
                job.progress = min(max(f, job.progress), 0.99)
                job.stage = "excitation" if f < 0.9 else "fit"

            try:
                if job.request.rig == "sim":
                    rig = self._sim_rig(job.request)
                    task = {
                        "kind": "identify",
                        "excitation": job.request.excitation.model_dump(mode="json"),
                        "rig": rig.model_dump(mode="json"),
                        "seed": job.request.seed,
                        "design": self._design(),
                        "n_modes": job.request.n_modes,
                    }
                else:
                    task = self._live_task(job, progress)
                job.stage = "fit" if job.request.rig == "live" else job.stage
                job.result = run_task(task, progress)
                job.status, job.stage, job.progress = "done", "done", 1.0
            except LabError as exc:
                job.status, job.stage = "failed", "failed"
                job.error = {"code": exc.code, "message": exc.message, "field": exc.field}
            except Exception as exc:  # noqa: BLE001 - a job fails; the server goes on
                log.exception("identification job %s failed", job.id)
                job.status, job.stage = "failed", "failed"
                job.error = {"code": "failed", "message": f"{type(exc).__name__}: {exc}",
                             "field": None}  # fmt: skip

    def _live_task(self, job: Job, progress: Any) -> dict[str, Any]:
        """Run the experiment on the rig itself (lease holder), return the analysis task."""
        lab = self.lab
        cfg = job.request.excitation
        if abs(cfg.rate_hz - lab.rate_hz) > 1e-9:
            raise LabError(422, "invalid", f"the rig runs at {lab.rate_hz:g} Hz",
                           "excitation.rate_hz")  # fmt: skip
        design = lab.loop.model
        exc: Excitation = design_excitation(cfg, FlexLinkModel(design.params, 5))
        status = lab.status.get(fresh=True)
        before_ctrl, before_ref = status["controller"], status["reference"]
        if status["mode"] != "IDLE":
            raise LabError(409, "conflict", f"the rig is {status['mode']}, not IDLE")
        lab.set_controller("joint_pd", {"kp": cfg.kp, "kd": cfg.kd})
        try:
            lab.set_reference(
                {"kind": "sampled", "times": exc.t.tolist(), "values": exc.reference.tolist()}
            )
            # From rest at θ = 0; 0.2 s over the experiment so that no row of it is the end's.
            started = lab.run(cfg.duration_s + 0.2, job.operator, home=True)
            run_id = started["run_id"]
            t0 = time.monotonic()
            deadline = t0 + 3.0 * cfg.duration_s + 30.0
            while lab.status.get(fresh=True)["mode"] == "RUNNING":
                if time.monotonic() > deadline:
                    lab.stop()
                    raise LabError(503, "timeout", "the identification run did not end")
                progress(0.9 * min((time.monotonic() - t0) / (cfg.duration_s + 0.2), 1.0))
                time.sleep(0.2)  # polling the rig's mode while a minute-long run goes on
            end = lab.status.get(fresh=True)
            if end["mode"] != "IDLE":
                raise LabError(409, "conflict", f"the run ended in {end['mode']}: {end['reason']}")
        finally:
            try:
                lab.set_controller(before_ctrl["name"], before_ctrl.get("gains") or {})
                lab.set_reference(before_ref)
            except Exception:  # noqa: BLE001 - restoring is best effort after a FAULT
                log.exception("could not restore the controller and reference")
        meta = lab.recorder.get(run_id)
        skipped = int(meta.get("cycles_skipped") or 0)
        if skipped:
            raise LabError(409, "conflict", f"the run skipped {skipped} loop cycles (an "
                           "overloaded machine): a frequency response needs every sample; "
                           "run it again")  # fmt: skip
        cols = self._run_columns(run_id)
        return {
            "kind": "analyse",
            "columns": cols,
            "meta": {"rig": "live", "run_id": run_id, "mode": "IDLE"},
            "excitation": cfg.model_dump(mode="json"),
            "design": design.params.to_dict(),
            "delay_s": float(status["backend"].get("transport_delay_s", 0.0) or 0.0),
            "n_modes": job.request.n_modes,
        }

    def _run_columns(self, run_id: int) -> dict[str, list[float]]:
        deadline = time.monotonic() + 60.0
        while self.lab.recorder.get(run_id).get("status") in ("recording", "finishing"):
            if time.monotonic() > deadline:
                raise LabError(503, "timeout", f"run {run_id} was not closed in time")
            time.sleep(0.2)  # the recorder closes the run's files just after the loop ends
        run = open_run(run_dir(self.lab.settings.data_dir, run_id))
        names = ["t", "hub_angle", "torque", "reference", "strain_0", "strain_1", "strain_2"]
        cols = run.columns(names)
        return {k: np.asarray(v, dtype=float).tolist() for k, v in cols.items()}
