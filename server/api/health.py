"""``GET /api/health``: is the server up, and in which mode is the loop."""

from __future__ import annotations

from fastapi import APIRouter

from ..deps import LabDep
from ..schemas import HealthOut

router = APIRouter(prefix="/api", tags=["health"])


@router.get("/health", response_model=HealthOut)
def read_health(lab: LabDep) -> dict:
    """Liveness: software version, backend kind, loop mode, uptime [s]."""
    return lab.health()
