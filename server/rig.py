"""The rig room: which backend the lab drives and, for the simulated rig, its configuration.

Owns the simulated rig's ``controlcore.simrig.SimRigConfig`` (the one definition: params,
modes, actuator, motor, gauges, seed; the settings' ``backend_options`` are its fields) and
builds backends from it: a picklable factory for the loop process, the config experiments run
on. A hardware rig is built by ``hw.make_backend`` with the settings' options and is not
editable.

May import: controlcore (model, simrig), hw (backend registry), server.config, server.errors.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import hw
from controlcore.model import FlexLinkModel
from controlcore.simrig import SimRigConfig, SimRigConfigError

from .config import Settings
from .errors import LabError

__all__ = ["Rig", "rig_config_update"]


def rig_config_update(
    config: SimRigConfig, changes: dict[str, Any], *, field_prefix: str = ""
) -> SimRigConfig:
    """``config`` with ``changes`` (ModelUpdate fields) applied; 422 naming the field."""
    try:
        return config.updated(changes)
    except SimRigConfigError as exc:
        field = f"{field_prefix}{exc.field}" if exc.field else field_prefix.rstrip(".") or None
        raise LabError(422, "invalid", str(exc), field) from exc


class Rig:
    """The backend the lab drives: kind, (sim) configuration, factories."""

    def __init__(self, settings: Settings) -> None:
        self.kind = settings.backend
        self.rate_hz = float(settings.rate_hz)
        self._options = dict(settings.backend_options)
        self.sim_config: SimRigConfig | None = None
        if self.kind == "sim":
            # Refused values (SimRigConfigError, a ValueError) stop the start-up, naming them.
            self.sim_config = SimRigConfig.parse(self._options)
            self.sim_config.build(self.rate_hz, "virtual")

    @property
    def editable(self) -> bool:
        return self.sim_config is not None

    def factory(self) -> Callable[[], Any]:
        """A picklable callable building the live backend (run in the loop process)."""
        if self.sim_config is not None:
            return functools.partial(self.sim_config.build, self.rate_hz, "realtime")
        return functools.partial(hw.make_backend, self.kind, **self._options)

    def plant_model(self) -> FlexLinkModel | None:
        """The simulated plant (all its modes), None for a hardware rig."""
        if self.sim_config is None:
            return None
        return FlexLinkModel(self.sim_config.flexlink_params, self.sim_config.n_modes)

    def torque_limit_nm(self) -> float | None:
        """The simulated rig's torque limit [N m] (None: a hardware rig, known only to it)."""
        if self.sim_config is None:
            return None
        rig = self.sim_config.build(self.rate_hz, "virtual")
        rig.configure()
        try:
            return float(rig.capabilities.torque_limit_nm)
        finally:
            rig.close()

    def updated(self, changes: dict[str, Any]) -> tuple[SimRigConfig, Callable[[], Any]]:
        """The new config with ``changes`` and its live factory (not applied yet)."""
        if self.sim_config is None:
            raise LabError(409, "conflict", "the hardware rig's model cannot be changed")
        config = rig_config_update(self.sim_config, changes)
        try:
            config.build(self.rate_hz, "virtual")
        except ValueError as exc:
            raise LabError(422, "invalid", str(exc)) from exc
        return config, functools.partial(config.build, self.rate_hz, "realtime")

    def view(self, design_model: FlexLinkModel) -> dict[str, Any]:
        """What ``GET /api/model`` shows."""
        cfg = self.sim_config.model_dump(mode="json") if self.sim_config else None
        out: dict[str, Any] = {
            "backend": self.kind,
            "editable": cfg is not None,
            # A hardware rig is what the design model says it is.
            "params": cfg["params"] if cfg else design_model.params.to_dict(),
            "design_model": design_model.describe(),
        }
        if cfg is not None and self.sim_config is not None:
            plant = FlexLinkModel(self.sim_config.flexlink_params, cfg["n_modes"])
            out.update(
                n_modes=cfg["n_modes"],
                actuator=cfg["actuator"],
                motor=cfg["motor"],
                gauge_noise_v=cfg["gauge_noise_v"],
                gauge_filter_hz=cfg["gauge_filter_hz"],
                design=cfg["design"],
                # what the controllers assume (the params above unless ``design`` says else)
                design_params=design_model.params.to_dict(),
                plant=plant.describe(),
            )
        return out
