"""``POST /api/simulate``: the same experiment in virtual time on a copy of the rig."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from ..deps import LabDep
from ..schemas import ERROR_RESPONSES, SimulateOut, SimulateRequest

router = APIRouter(
    prefix="/api",
    tags=["simulate"],
    responses={**ERROR_RESPONSES, 503: {"description": "Simulation worker busy or timed out."}},
)


@router.post("/simulate", response_model=SimulateOut)
def simulate_experiment(lab: LabDep, request: SimulateRequest) -> dict[str, Any]:
    """Run controller + reference for ``duration_s`` [s] of virtual time on a copy of the model;
    the live rig is never touched. Omitted parts default to the live settings."""
    body: dict[str, Any] = {
        "duration_s": request.duration_s,
        "decimate": request.decimate,
        "fields": request.fields,
    }
    if request.controller is not None:
        gains = request.controller.gains
        body["controller"] = {
            "name": request.controller.name,
            "gains": gains.model_dump() if gains is not None else {},
        }
        if request.controller.design_delay_s is not None:  # the predictor's delay, held
            body["controller"]["design_delay_s"] = request.controller.design_delay_s
    if request.reference is not None:
        body["reference"] = request.reference.model_dump()
    if request.model is not None:
        body["model"] = request.model.model_dump(exclude_none=True)
    return lab.simulate(body)
