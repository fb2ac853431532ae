"""What a loop command builds, outside the cycle: controllers, references, the design model.

Validation names the field (``LoopCommandError`` with code "invalid" and ``field``
"gains.kp", or "not_found" for an unknown name); the slow part (LQR and Kalman designs,
shapers on the closed loop) runs here, in the caller's thread or a ``LoopProcess``'s parent,
so the cycle only swaps a reference to what was built.
"""

from __future__ import annotations

import collections
import copy
import json
from typing import Any

from pydantic import ValidationError

from .backend import Backend
from .controllers.base import Controller
from .controllers.choice import ControllerChoice
from .model import FlexLinkModel
from .params import FlexLinkParams
from .references import Reference, parse_reference_spec

__all__ = [
    "ControllerDesigns",
    "LoopCommandError",
    "build_controller",
    "build_reference",
    "command_error",
    "design_model",
    "design_params",
    "follows_the_controller",
]


class LoopCommandError(Exception):
    """A command was refused. ``code``: "conflict" (wrong mode), "invalid" (bad value,
    ``field`` names it) or "not_found" (unknown name)."""

    def __init__(self, code: str, message: str, field: str | None = None) -> None:
        super().__init__(message)
        self.code = code
        self.message = message
        self.field = field


def command_error(exc: Exception, prefix: str) -> LoopCommandError:
    """A pydantic ValidationError (or ValueError) as an 'invalid' command error naming the field."""
    if isinstance(exc, ValidationError):
        first = exc.errors()[0]
        field = ".".join(str(p) for p in (prefix, *first.get("loc", ())) if p != "")
        return LoopCommandError("invalid", f"{field}: {first.get('msg', str(exc))}", field)
    return LoopCommandError("invalid", f"{prefix}: {exc}", prefix)


def design_params(backend: Backend) -> FlexLinkParams | None:
    """What the controllers assume of the rig: a sim rig's ``design_params`` (its truth unless
    its ``design`` says otherwise), else the backend's own ``params`` (None: unknown)."""
    return getattr(backend, "design_params", None) or backend.params


def design_model(backend: Backend) -> FlexLinkModel:
    """The model the estimator and controllers design on: ``design_params(backend)`` (a sim
    rig's design, by default its own parameters) or the paper rig, with as many modes as the
    gauges can resolve (≤ 3)."""
    params = design_params(backend) or FlexLinkParams.paper()
    return FlexLinkModel(params, min(3, backend.capabilities.n_gauges))


def build_controller(
    model: FlexLinkModel,
    dt: float,
    name: str,
    gains: dict[str, Any],
    delay_s: float = 0.0,
    design_delay_s: float | None = None,
) -> Controller:
    """Validate and design a controller (slow: may solve Riccati equations). Not real time.

    Raises ``LoopCommandError``: "not_found" for an unknown name, "invalid" naming the gain.
    """
    if not isinstance(gains, dict):
        raise LoopCommandError("invalid", "gains must be an object", "gains")
    try:
        choice = ControllerChoice(name=name, gains=gains, design_delay_s=design_delay_s)
    except ValidationError as exc:
        first = exc.errors()[0]
        if tuple(first.get("loc", ())) == ("name",):
            raise LoopCommandError("not_found", first["msg"], "name") from exc
        raise command_error(exc, "") from exc
    try:
        return choice.build(model, dt, delay_s=delay_s)
    except Exception as exc:  # a design failure (e.g. no stabilising solution)
        raise command_error(exc, "gains") from exc


class ControllerDesigns:
    """Controllers designed for one model, period and delay, kept by (name, gains): switching
    back to a law already designed costs a copy (~0.1 ms), not a design (an LQR with its
    Kalman filter: ~20 ms). Each ``build`` returns a fresh instance in its reset state."""

    def __init__(self, model: FlexLinkModel, dt: float, delay_s: float, size: int = 16) -> None:
        self.model, self.dt, self.delay_s, self.size = model, dt, delay_s, size
        self._protos: collections.OrderedDict[tuple[str, str], Controller] = (
            collections.OrderedDict()
        )

    def build(
        self, name: str, gains: dict[str, Any], design_delay_s: float | None = None
    ) -> Controller:
        """``design_delay_s`` [s]: the delay the controller assumes (None: the rig's)."""
        try:
            key: tuple[str, str] | None = (
                str(name),
                json.dumps(gains, sort_keys=True) + f"|{design_delay_s!r}",
            )
        except (TypeError, ValueError):
            key = None  # not JSON: let validation name the problem, keep nothing
        proto = self._protos.get(key) if key is not None else None
        if proto is None:
            proto = build_controller(
                self.model, self.dt, name, gains, self.delay_s, design_delay_s
            )
            if key is not None:
                self._protos[key] = proto
                while len(self._protos) > self.size:
                    self._protos.popitem(last=False)
        elif key is not None:
            self._protos.move_to_end(key)
        # The prototype is never run; a deep copy shares only the (read-only) design model.
        return copy.deepcopy(proto, {id(self.model): self.model})


def build_reference(
    model: FlexLinkModel,
    rate_hz: float,
    spec: dict[str, Any],
    controller: Controller | None = None,
    delay_s: float = 0.0,
) -> tuple[Reference, dict[str, Any]]:
    """Validate and build a reference, its shaper designed on the closed loop of ``controller``
    when the spec gives no frequency/damping. Returns it and its clean spec. Not real time.

    Raises ``LoopCommandError``: "not_found" for an unknown kind, "invalid" naming the field.
    """
    if not isinstance(spec, dict):
        raise LoopCommandError("invalid", "reference must be an object", "reference")
    try:
        parsed = parse_reference_spec(spec)
    except ValidationError as exc:
        first = exc.errors()[0]
        if first.get("type") in ("union_tag_invalid", "union_tag_not_found"):
            raise LoopCommandError("not_found", first["msg"], "kind") from exc
        raise command_error(exc, "reference") from exc
    try:
        ref = parsed.build(model, loop_rate_hz=rate_hz, controller=controller, delay_s=delay_s)
    except Exception as exc:
        raise command_error(exc, "reference") from exc
    return ref, parsed.model_dump()


def follows_the_controller(spec: dict[str, Any]) -> bool:
    """The reference's shaper is designed on the closed loop, so a new controller redesigns it."""
    return spec.get("shaper", "none") != "none" and (
        spec.get("shaper_frequency_hz") is None or spec.get("shaper_damping") is None
    )
