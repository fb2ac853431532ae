"""``GET /api/state``: the latest sample, the mode with its reason, controller, loop timing."""

from __future__ import annotations

from fastapi import APIRouter

from ..deps import LabDep
from ..schemas import StateOut

router = APIRouter(prefix="/api", tags=["state"])


@router.get("/state", response_model=StateOut)
def read_state(lab: LabDep) -> dict:
    """The newest sample (SI units), mode and reason, controller, reference, loop timing."""
    return lab.state()
