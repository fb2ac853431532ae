"""The controller contract and the registry behind ``make_controller``.

Every controller is a class with a pydantic ``Gains`` model (units, bounds, defaults,
description: one definition serves validation, the OpenAPI schema, the web form and the CLI)
and the real-time method ``update(measurement, reference) -> torque``.

Contract:
- ``update`` is the real-time path: no I/O, no logging, no allocation worth naming; it may only
  use the ``Measurement`` (encoder, gauges and estimates from them), never the plant's state.
- ``set_gains(**changes)`` validates and stores new gains; they take effect at the next
  ``update`` (a cycle boundary), keeping the controller's internal states.
- ``reset()`` clears internal states (integrators, filters).
- ``delay_s`` [s] is the rig's known command-to-torque transport delay
  (``Capabilities.transport_delay_s``); model-based estimators predict over it.
- Rates and integrals use the measured interval between readings (``Measurement.t``), never
  the nominal ``dt`` alone.
- ``linear_form()`` returns the law linearised about a set-point as a discrete state space
  from (θ, ε…, θ_d) to τ (``controlcore.controllers.linear``), for ``controlcore.margins``.
- ``bumpless_from(measurement, reference, torque)`` prepares the internal states so that the
  first output after a switch equals ``torque`` as far as the law allows (filters start from
  the measurement; the difference is absorbed by an integrator or by a ``TransferOffset`` that
  decays onto the new law).
"""

from __future__ import annotations

import abc
import copy
import math
from typing import Any, ClassVar

from pydantic import BaseModel, ConfigDict

from ..model import FlexLinkModel
from ..signals import Measurement, RefSample
from .linear import LinearForm

__all__ = [
    "Gains",
    "Controller",
    "TransferOffset",
    "GainCommit",
    "register",
    "make_controller",
    "controller_classes",
]


class Gains(BaseModel):
    """Base of every gain model: unknown fields refused, NaN/inf refused, frozen."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class Controller(abc.ABC):
    name: ClassVar[str]
    description: ClassVar[str]
    Gains: ClassVar[type[Gains]]
    #: Named gain sets (changes from the defaults), e.g. "paper": the paper-faithful gains.
    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {}
    #: False for a law that ignores the reference (open loop): the supervisor's slow-divergence
    #: check, which weighs the tracking error against the reference, then stands aside.
    follows_reference: ClassVar[bool] = True

    def __init__(
        self,
        model: FlexLinkModel,
        dt: float = 1e-3,
        gains: Gains | None = None,
        *,
        delay_s: float = 0.0,
    ) -> None:
        if not dt > 0:
            raise ValueError(f"dt must be > 0, got {dt}")
        if not (math.isfinite(delay_s) and 0.0 <= delay_s <= 0.1):
            raise ValueError(f"delay_s must be in [0, 0.1] s, got {delay_s}")
        self.model = model
        self.dt = float(dt)
        self.delay_s = float(delay_s)
        self.gains = gains if gains is not None else self.Gains()
        self._apply_gains()
        self.reset()

    def set_gains(self, **changes: Any) -> Gains:
        """Validate and apply new gains (merged with the current ones)."""
        self.prepare_gains(**changes)()
        return self.gains

    def prepare_gains(self, **changes: Any) -> GainCommit:
        """Validate new gains and precompute what depends on them, outside the loop.

        Returns a cheap ``commit()`` for the loop thread (a ``GainCommit``). The design work
        (``_apply_gains``, which may solve Riccati equations for milliseconds) runs here on a
        shallow copy; the commit only rebinds the attributes that ``_apply_gains`` rebound, so
        internal states the loop updated meanwhile are kept.
        """
        merged = {**self.gains.model_dump(), **changes}
        gains = self.Gains.model_validate(merged)
        shadow = copy.copy(self)
        shadow.gains = gains
        before = dict(vars(shadow))
        shadow._apply_gains()
        after = vars(shadow)
        updates = {k: v for k, v in after.items() if k not in before or before[k] is not v}
        updates["gains"] = gains
        return GainCommit(updates, self)

    def apply_updates(self, updates: dict[str, Any]) -> None:
        """Rebind the attributes of a prepared gain change (cycle boundary, loop thread).

        A redesigned estimator (anything with ``adopt_state``, e.g. the delay observer) takes
        over the running state of the one it replaces, so the estimate carries on even when
        the design was made on another copy of the controller (another process).
        """
        for key, new in updates.items():
            adopt = getattr(new, "adopt_state", None)
            if adopt is not None:
                adopt(self.__dict__.get(key))
        self.__dict__.update(updates)

    def _apply_gains(self) -> None:  # noqa: B027 - optional hook
        """Recompute derived coefficients after a gain change (not on the real-time path)."""

    @abc.abstractmethod
    def reset(self) -> None: ...

    @abc.abstractmethod
    def update(self, m: Measurement, ref: RefSample) -> float:
        """Torque [N m] for this cycle. Real-time path."""

    def bumpless_from(self, m: Measurement, ref: RefSample, torque: float) -> None:  # noqa: B027
        """Prepare states so the next output continues from ``torque``; default: nothing."""

    def linear_form(self, estimator: Any = None) -> LinearForm:
        """The law linearised about a set-point: (θ, ε…, θ_d) → τ, one period per step.

        ``estimator`` is the loop's ``controlcore.estimation.Estimator`` whose Measurement the
        law reads (default: one with the default filters at this dt); laws fed only by the
        encoder and gauges ignore it.
        """
        raise NotImplementedError(f"{self.name} has no linear form")

    def _estimator(self, estimator: Any = None) -> Any:
        if estimator is not None:
            return estimator
        from ..estimation import Estimator

        return Estimator(self.model, self.dt)

    def _interval(self, t: float) -> float:
        """Seconds since the previous update's reading (dt on the first one or a repeat)."""
        prev = self._t_prev
        self._t_prev = t
        h = t - prev
        return h if 0.0 < h < 1.0 else self.dt


class GainCommit:
    """A prepared gain change: ``updates`` (attribute → new value, picklable) and, called, the
    commit onto the controller it was prepared for. ``apply_to(controller)`` commits onto
    another copy (the loop process's child): pickling keeps ``updates`` only."""

    __slots__ = ("updates", "_target")

    def __init__(self, updates: dict[str, Any], target: Controller | None = None) -> None:
        self.updates = updates
        self._target = target

    def __call__(self) -> None:
        if self._target is None:
            raise RuntimeError("this GainCommit was unpickled: use apply_to(controller)")
        self._target.apply_updates(self.updates)

    def apply_to(self, controller: Controller) -> None:
        controller.apply_updates(self.updates)

    def __getstate__(self) -> dict[str, Any]:
        return {"updates": self.updates}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.updates = state["updates"]
        self._target = None


class TransferOffset:
    """A torque offset that decays to zero: bumpless transfer for laws without an integrator.

    ``arm(delta)`` stores the difference between the torque applied before a switch and what
    the new law asks for; ``next()`` returns it and lets it decay as exp(−t/T) with
    ``time_constant`` T [s], so the output moves smoothly onto the new law. Real-time safe.
    """

    __slots__ = ("value", "_decay", "_dt", "_tc")

    def __init__(self, dt: float, time_constant: float = 0.2) -> None:
        if not (time_constant > 0 and math.isfinite(time_constant)):
            raise ValueError(f"time_constant must be finite and > 0 s, got {time_constant}")
        self._decay = math.exp(-dt / time_constant)
        self._dt, self._tc = dt, time_constant
        self.value = 0.0  # [N m]

    def arm(self, delta: float) -> None:
        self.value = float(delta) if math.isfinite(delta) else 0.0

    def clear(self) -> None:
        self.value = 0.0

    def next(self, h: float | None = None) -> float:
        """Offset [N m] for this cycle; decays for the next one over ``h`` [s] (None: dt)."""
        v = self.value
        if v != 0.0:
            decay = self._decay if h is None or h == self._dt else math.exp(-h / self._tc)
            self.value = v * decay if abs(v) > 1e-12 else 0.0
        return v


_REGISTRY: dict[str, type[Controller]] = {}


def register(cls: type[Controller]) -> type[Controller]:
    """Class decorator adding a controller to the registry under ``cls.name``."""
    if cls.name in _REGISTRY:
        raise ValueError(f"controller {cls.name!r} registered twice")
    _REGISTRY[cls.name] = cls
    return cls


def controller_classes() -> dict[str, type[Controller]]:
    """Name → class of every registered controller."""
    return dict(_REGISTRY)


def make_controller(
    name: str,
    *,
    model: FlexLinkModel | None = None,
    dt: float = 1e-3,
    delay_s: float = 0.0,
    **gains: Any,
) -> Controller:
    """Build a registered controller by name with validated gains.

    ``model`` defaults to the paper rig with 3 modes (what the rig's estimator can see);
    ``delay_s`` [s] is the rig's transport delay.
    Raises ``KeyError`` for an unknown name and ``pydantic.ValidationError`` for bad gains.
    """
    try:
        cls = _REGISTRY[name]
    except KeyError:
        raise KeyError(f"unknown controller {name!r}; choose from {sorted(_REGISTRY)}") from None
    model = model if model is not None else FlexLinkModel()
    return cls(model, dt, cls.Gains.model_validate(gains), delay_s=delay_s)
