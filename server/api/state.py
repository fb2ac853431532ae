"""``GET /api/state``: the latest sample, the mode with its reason, controller, loop timing."""

from __future__ import annotations

from fastapi import APIRouter, Request

from ..deps import LabDep
from ..schemas import StateOut

router = APIRouter(prefix="/api", tags=["state"])


@router.get("/state", response_model=StateOut)
def read_state(lab: LabDep, request: Request) -> dict:
    """The newest sample (SI units), mode and reason, controller, reference, loop timing,
    and ``storage`` (as in ``GET /api/health``: the lab database and the data directory)."""
    out = lab.state()
    room = getattr(request.app.state, "classroom", None)
    if room is not None:
        out["storage"] = room.storage()
    return out
