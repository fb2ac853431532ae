"""``/api/identify``: identification jobs (excite → FRF → modal fit) and adopting their model.

``POST /api/identify`` answers 202 with the job (``id``, ``status``, ``progress``); poll
``GET /api/identify/{id}`` for progress and, when ``status`` is ``done``, the result. A sim
job needs no lease; ``rig: "live"`` runs on the rig and needs the operator lease.
``POST /api/identify/{id}/adopt`` fits rig parameters to the job's modes and redesigns.
"""

from __future__ import annotations

import threading
from typing import Any

from fastapi import APIRouter, Request

from ..deps import LabDep, TokenDep
from ..identify import AdoptRequest, IdentifyRequest, IdentifyService
from ..schemas import ERROR_RESPONSES

router = APIRouter(prefix="/api", tags=["identify"], responses=ERROR_RESPONSES)
_MAKE = threading.Lock()


def service(request: Request, lab: Any) -> IdentifyService:
    """The app's identification service (made on first use, one per app)."""
    state = request.app.state
    with _MAKE:
        svc = getattr(state, "identify", None)
        if svc is None or svc.lab is not lab:
            svc = IdentifyService(lab)
            state.identify = svc
    return svc


@router.post("/identify", status_code=202)
def start_identification(
    request: Request, lab: LabDep, token: TokenDep, body: IdentifyRequest | None = None
) -> dict[str, Any]:
    """Start a job: the excitation on a sim copy of the rig (default) or, with the operator
    lease, on the rig itself. 409 while two jobs are already running or waiting."""
    body = body or IdentifyRequest()
    operator = lab.lease.require(token) if body.rig == "live" else None
    return service(request, lab).submit(body, operator)


@router.get("/identify/{job_id}")
def read_identification(request: Request, lab: LabDep, job_id: str) -> dict[str, Any]:
    """A job: ``status`` (queued, running, done, failed), ``progress`` 0..1, ``result``."""
    return service(request, lab).get(job_id)


@router.post("/identify/{job_id}/adopt")
def adopt_identification(
    request: Request, lab: LabDep, token: TokenDep, job_id: str, body: AdoptRequest | None = None
) -> dict[str, Any]:
    """Fit rig parameters to the job's modes, redesign the laws on them and recompute their
    margins; with ``apply`` (and the operator lease) make it the design model."""
    body = body or AdoptRequest()
    if body.apply:
        lab.lease.require(token)
    return service(request, lab).adopt(job_id, body)
