"""Controllers: the catalogue with gain schemas, the one in use, live gain changes."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Body

from ..deps import LabDep, OperatorDep
from ..errors import LabError
from ..schemas import (
    CONTROLLER_EXAMPLE,
    ERROR_RESPONSES,
    ControllerChoice,
    ControllerInfo,
    ControllerOut,
    GainsPatch,
)

router = APIRouter(prefix="/api", tags=["controller"], responses=ERROR_RESPONSES)


@router.get("/controllers", response_model=list[ControllerInfo])
def list_controllers(lab: LabDep) -> list[dict[str, Any]]:
    """Every controller with the JSON schema of its gains (units, bounds, defaults)."""
    return lab.controllers()


@router.get("/controller", response_model=ControllerOut)
def read_controller(lab: LabDep) -> dict[str, Any]:
    """The controller in use and all its gains."""
    return lab.controller()


@router.put("/controller", response_model=ControllerOut)
def set_controller(
    lab: LabDep,
    operator: OperatorDep,
    choice: Annotated[
        ControllerChoice,  # type: ignore[valid-type]
        Body(openapi_examples={"strain feedback": {"value": CONTROLLER_EXAMPLE}}),
    ],
) -> dict[str, Any]:
    """Choose a controller and its gains (omitted gains take defaults); bumpless when running."""
    if choice.design_delay_s is not None:  # the live predictor assumes the rig's own delay
        raise LabError(
            422,
            "invalid",
            "design_delay_s: the live loop's predictor assumes the rig's delay; "
            "hold a design delay in POST /api/simulate",
            "design_delay_s",
        )
    gains = choice.gains.model_dump() if choice.gains is not None else {}
    return lab.set_controller(choice.name, gains)


@router.patch("/controller/gains", response_model=ControllerOut)
def update_gains(lab: LabDep, operator: OperatorDep, patch: GainsPatch) -> dict[str, Any]:
    """Change some gains of the current controller, live (applied at the next cycle)."""
    return lab.set_gains(patch.gains)
