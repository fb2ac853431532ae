"""The rig room: which backend the lab drives and, for the simulated rig, its configuration.

Owns the editable description of the simulated rig (``sim_config``: params overrides, number of
modes, actuator non-idealities, gauge noise/offset, seed) and builds backends from it: a
picklable factory for the loop process, a virtual-clock copy for experiments. A hardware rig
is built by ``hw.make_backend`` with the settings' options and is not editable.

May import: controlcore (params, model), hw (backends), server.config, server.errors.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
from collections.abc import Callable
from typing import Any

import hw
from controlcore.model import FlexLinkModel
from controlcore.params import FlexLinkParams
from hw.sim import ActuatorOptions, SimRig

from .config import Settings
from .errors import LabError

__all__ = ["Rig", "default_sim_config", "build_sim", "apply_model_update"]

_PARAM_FIELDS = ("payload_mass", "payload_inertia", "hub_inertia", "hub_friction", "damping_ratios")
_ACTUATOR_FIELDS = ("coulomb_friction_nm", "backlash_rad", "delay_s")
_TOP_FIELDS = ("n_modes", "gauge_noise_v", "gauge_offset_v", "seed")


def default_sim_config() -> dict[str, Any]:
    """The paper rig as ``SimRig`` builds it by default (read from its signature)."""
    defaults = {
        name: p.default
        for name, p in inspect.signature(SimRig.__init__).parameters.items()
        if p.default is not inspect.Parameter.empty
    }
    return {
        "params": FlexLinkParams.paper().to_dict(),
        "n_modes": int(defaults["n_modes"]),
        "actuator": dataclasses.asdict(ActuatorOptions()),
        "gauge_noise_v": float(defaults["gauge_noise_v"]),
        "gauge_offset_v": float(defaults["gauge_offset_v"]),
        "seed": defaults["seed"],
    }


def build_sim(config: dict[str, Any], rate_hz: float, clock: str = "realtime") -> SimRig:
    """A SimRig from a ``sim_config`` dict. Raises ValueError for refused values."""
    return SimRig(
        FlexLinkParams.from_dict(dict(config["params"])),
        int(config["n_modes"]),
        dt=1.0 / rate_hz,
        clock=clock,  # type: ignore[arg-type]
        actuator=ActuatorOptions(**config["actuator"]),
        gauge_noise_v=float(config.get("gauge_noise_v", 0.0)),
        gauge_offset_v=float(config.get("gauge_offset_v", 0.0)),
        seed=config.get("seed", 0),
    )


def apply_model_update(config: dict[str, Any], changes: dict[str, Any]) -> dict[str, Any]:
    """A new ``sim_config`` with ``changes`` (ModelUpdate fields) applied; validated."""
    new = {**config, "params": dict(config["params"]), "actuator": dict(config["actuator"])}
    for key, value in changes.items():
        if value is None:
            continue
        if key in _PARAM_FIELDS:
            new["params"][key] = tuple(value) if isinstance(value, list) else value
        elif key in _ACTUATOR_FIELDS:
            new["actuator"][key] = value
        elif key in _TOP_FIELDS:
            new[key] = value
        else:
            raise LabError(422, "invalid", f"unknown model field {key!r}", key)
    try:  # let the physics classes check the combination
        FlexLinkParams.from_dict(dict(new["params"]))
        ActuatorOptions(**new["actuator"])
    except (ValueError, TypeError) as exc:
        field = next((k for k in changes if k in str(exc)), None)
        raise LabError(422, "invalid", str(exc), field) from exc
    return new


class Rig:
    """The backend the lab drives: kind, (sim) configuration, factories."""

    def __init__(self, settings: Settings) -> None:
        self.kind = settings.backend
        self.rate_hz = float(settings.rate_hz)
        self._options = dict(settings.backend_options)
        self.sim_config: dict[str, Any] | None = None
        if self.kind == "sim":
            self.sim_config = self._initial_sim_config(dict(self._options))

    def _initial_sim_config(self, options: dict[str, Any]) -> dict[str, Any]:
        config = default_sim_config()
        config["params"].update(options.pop("params", {}))
        config["actuator"].update(options.pop("actuator", {}))
        for key in _TOP_FIELDS:
            if key in options:
                config[key] = options.pop(key)
        if options:
            raise ValueError(f"unknown sim backend option(s): {', '.join(sorted(options))}")
        build_sim(config, self.rate_hz, "virtual")  # refuse bad values before anything starts
        return config

    @property
    def editable(self) -> bool:
        return self.sim_config is not None

    def factory(self) -> Callable[[], Any]:
        """A picklable callable building the live backend (run in the loop process)."""
        if self.sim_config is not None:
            return functools.partial(build_sim, self.sim_config, self.rate_hz, "realtime")
        return functools.partial(hw.make_backend, self.kind, **self._options)

    def experiment_config(self, changes: dict[str, Any] | None = None) -> dict[str, Any]:
        """The sim config an experiment runs on: this rig's (or the paper rig) plus changes."""
        config = self.sim_config or default_sim_config()
        return apply_model_update(config, changes) if changes else config

    def updated(self, changes: dict[str, Any]) -> tuple[dict[str, Any], Callable[[], Any]]:
        """The new config with ``changes`` and its live factory (not applied yet)."""
        if self.sim_config is None:
            raise LabError(409, "conflict", "the hardware rig's model cannot be changed")
        config = apply_model_update(self.sim_config, changes)
        try:
            build_sim(config, self.rate_hz, "virtual")
        except ValueError as exc:
            raise LabError(422, "invalid", str(exc)) from exc
        return config, functools.partial(build_sim, config, self.rate_hz, "realtime")

    def view(self, design_model: FlexLinkModel) -> dict[str, Any]:
        """What ``GET /api/model`` shows."""
        cfg = self.sim_config
        out: dict[str, Any] = {
            "backend": self.kind,
            "editable": cfg is not None,
            # A hardware rig is what the design model says it is.
            "params": cfg["params"] if cfg else design_model.params.to_dict(),
            "design_model": design_model.describe(),
        }
        if cfg is not None:
            plant = FlexLinkModel(FlexLinkParams.from_dict(dict(cfg["params"])), cfg["n_modes"])
            out.update(
                n_modes=cfg["n_modes"],
                actuator=cfg["actuator"],
                gauge_noise_v=cfg["gauge_noise_v"],
                plant=plant.describe(),
            )
        return out
