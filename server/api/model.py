"""``GET/PUT /api/model``: the simulated rig's parameters (editable on the sim backend)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from ..deps import LabDep, OperatorDep
from ..schemas import ERROR_RESPONSES, ModelOut, ModelUpdate

router = APIRouter(prefix="/api", tags=["model"], responses=ERROR_RESPONSES)


@router.get("/model", response_model=ModelOut)
def read_model(lab: LabDep) -> dict[str, Any]:
    """The rig's physical parameters (SI), modes, actuator options and the design model."""
    return lab.model()


@router.put("/model", response_model=ModelOut)
def update_model(lab: LabDep, operator: OperatorDep, update: ModelUpdate) -> dict[str, Any]:
    """Rebuild the simulated rig with these changes (``{}``: the same rig, at rest); sim
    backend only, 409 while running."""
    return lab.set_model(update.model_dump(exclude_none=True))
