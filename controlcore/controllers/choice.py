"""``ControllerChoice``: a control law by name with its gains — the one spec of a controller.

Used by ``controlcore.experiment.ExperimentSpec``, the server's requests and the CLI's specs:

    ControllerChoice(name="strain_feedback", gains={"kp": 3.0}).build(model, dt)

Validation names the field: an unknown name fails on ``name`` (listing the choices), a bad
gain on ``gains.<gain>`` (pydantic error locations ``("name",)`` and ``("gains", "kp")``),
so a request handler can answer 422 with the offending field. Omitted gains take their
defaults; ``gains`` keeps exactly what was given (``resolved_gains()`` has them all).
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator
from pydantic_core import InitErrorDetails, PydanticCustomError

from ..model import FlexLinkModel
from . import controller_classes
from .base import Controller, Gains

__all__ = ["ControllerChoice", "controller_names"]


def controller_names() -> tuple[str, ...]:
    """Every registered control law, sorted (the one list of controller kinds)."""
    return tuple(sorted(controller_classes()))


class ControllerChoice(BaseModel):
    """A controller ``name`` and some of its ``gains`` (SI, see each law's Gains model)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    name: str = Field(min_length=1, max_length=64, description="controller name")
    gains: dict[str, Any] = Field(
        default_factory=dict, description="gains (omitted ones take their defaults)"
    )
    design_delay_s: float | None = Field(
        None,
        ge=0.0,
        le=0.1,
        description=(
            "[s] the command-to-torque delay the controller's predictor assumes (None: the "
            "rig's). Hold it and vary the rig's delay to see the delay margin in time"
        ),
    )

    @model_validator(mode="wrap")
    @classmethod
    def _check(cls, data: Any, handler: Any) -> ControllerChoice:
        if isinstance(data, dict) and data.get("gains", ...) is None:
            data = {**data, "gains": {}}  # JSON null: the defaults
        self = handler(data)
        classes = controller_classes()
        if self.name not in classes:
            raise ValidationError.from_exception_data(
                cls.__name__,
                [
                    InitErrorDetails(
                        type=PydanticCustomError(
                            "unknown_controller",
                            "unknown controller '{name}'; choose from {choices}",
                            {"name": self.name, "choices": ", ".join(sorted(classes))},
                        ),
                        loc=("name",),
                        input=self.name,
                    )
                ],
            )
        try:
            classes[self.name].Gains.model_validate(self.gains)
        except ValidationError as exc:
            # Re-raise under "gains" so the location reads gains.<field>.
            errors = [
                InitErrorDetails(
                    type=e["type"],
                    loc=("gains", *e["loc"]),
                    input=e["input"],
                    ctx=e.get("ctx", {}),
                )
                for e in exc.errors()
            ]
            raise ValidationError.from_exception_data(cls.__name__, errors) from None
        return self

    @property
    def controller_class(self) -> type[Controller]:
        return controller_classes()[self.name]

    def resolved_gains(self) -> Gains:
        """All gains: the given ones over the law's defaults."""
        return self.controller_class.Gains.model_validate(self.gains)

    def build(self, model: FlexLinkModel, dt: float, delay_s: float = 0.0) -> Controller:
        """The controller, designed on ``model`` for period ``dt`` [s] and the rig's known
        command-to-torque delay ``delay_s`` [s] (``design_delay_s`` overrides it)."""
        assumed = delay_s if self.design_delay_s is None else self.design_delay_s
        return self.controller_class(model, dt, self.resolved_gains(), delay_s=assumed)
