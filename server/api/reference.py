"""``GET/PUT /api/reference``: kind and parameters of the reference trajectory."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Body

from ..deps import LabDep, OperatorDep
from ..schemas import ERROR_RESPONSES, ReferenceSpec

router = APIRouter(prefix="/api", tags=["reference"], responses=ERROR_RESPONSES)

_EXAMPLES = {
    "step": {"summary": "90° step", "value": {"kind": "step", "amplitude": 1.57}},
    "sine": {
        "summary": "15° sine at 0.318 Hz",
        "value": {"kind": "sine", "amplitude": 0.2617, "frequency_hz": 0.318},
    },
}


@router.get("/reference")
def read_reference(lab: LabDep) -> dict[str, Any]:
    """The reference in use: ``kind`` and its parameters (angles [rad], times [s], [Hz])."""
    return lab.reference()


@router.put("/reference")
def set_reference(
    lab: LabDep,
    operator: OperatorDep,
    spec: Annotated[ReferenceSpec, Body(openapi_examples=_EXAMPLES)],
) -> dict[str, Any]:
    """Set the reference; its time restarts at 0 with the next run."""
    return lab.set_reference(spec.model_dump())
