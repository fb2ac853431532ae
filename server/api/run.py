"""Run control: ``POST /api/run``, ``/api/stop``, ``/api/estop`` (anyone), ``/api/reset``."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from ..deps import LabDep, OperatorDep
from ..schemas import ERROR_RESPONSES, ModeOut, RunOut, RunRequest

router = APIRouter(prefix="/api", tags=["run"], responses=ERROR_RESPONSES)


@router.post("/run", response_model=RunOut)
def start_run(lab: LabDep, operator: OperatorDep, body: RunRequest | None = None) -> dict[str, Any]:
    """IDLE → RUNNING, recorded as a new run; with ``duration_s`` [s] it stops by itself."""
    return lab.run(body.duration_s if body is not None else None, operator=operator)


@router.post("/stop", response_model=RunOut)
def stop_run(lab: LabDep, operator: OperatorDep) -> dict[str, Any]:
    """RUNNING → IDLE with zero torque; the run's recording is closed."""
    return lab.stop()


@router.post("/estop", response_model=ModeOut)
def emergency_stop(lab: LabDep) -> dict[str, Any]:
    """Emergency stop from anyone, no lease needed: zero torque now, latched until reset."""
    return lab.estop()


@router.post("/reset", response_model=ModeOut)
def reset_fault(lab: LabDep, operator: OperatorDep) -> dict[str, Any]:
    """FAULT/ESTOP → IDLE."""
    return lab.reset()
