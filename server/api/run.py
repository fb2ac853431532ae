"""Run control: ``POST /api/run``, ``/api/stop``, ``/api/estop`` (anyone), ``/api/reset``,
``/api/home``."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from ..deps import LabDep, OperatorDep
from ..schemas import ERROR_RESPONSES, HomeOut, ModeOut, ResetRequest, RunOut, RunRequest

router = APIRouter(prefix="/api", tags=["run"], responses=ERROR_RESPONSES)


@router.post("/run", response_model=RunOut)
def start_run(lab: LabDep, operator: OperatorDep, body: RunRequest | None = None) -> dict[str, Any]:
    """IDLE → RUNNING, recorded as a new run; with ``duration_s`` [s] it stops by itself.

    By default the arm is homed first (blocking, as ``POST /api/home``), so a repeated run
    starts from the same state; ``{"home": false}`` starts from wherever the arm is."""
    body = body or RunRequest()
    return lab.run(body.duration_s, operator=operator, home=body.home)


@router.post("/stop", response_model=RunOut)
def stop_run(lab: LabDep, operator: OperatorDep) -> dict[str, Any]:
    """RUNNING → IDLE with zero torque; the run's recording is closed."""
    return lab.stop()


@router.post("/estop", response_model=ModeOut)
def emergency_stop(lab: LabDep) -> dict[str, Any]:
    """Emergency stop from anyone, no lease needed: zero torque now, latched until reset."""
    return lab.estop()


@router.post("/reset", response_model=ModeOut)
def reset_fault(
    lab: LabDep, operator: OperatorDep, body: ResetRequest | None = None
) -> dict[str, Any]:
    """FAULT/ESTOP → IDLE. With ``{"rig": true}`` the simulated rig is also rebuilt at rest at
    θ = 0 (409 on a hardware rig)."""
    return lab.reset(rig=body.rig if body is not None else False)


@router.post("/home", response_model=HomeOut)
def home_arm(lab: LabDep, operator: OperatorDep) -> dict[str, Any]:
    """A slow joint move back to θ = 0 at rest (torque capped at 1 N·m; works beyond the hub
    angle limit), then IDLE "homed". Blocks until done (seconds: the move takes 1.875 |θ| /
    1.5 rad/s plus settling). From FAULT/ESTOP: reset first. 409 while running or when the
    move ends in FAULT (e.g. "homing timed out"); 503 when the loop is down."""
    return lab.home()
