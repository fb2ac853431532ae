"""The controllers, each registered under its name (see ``base`` for the contract).

=================== ===========================================================================
name                law
=================== ===========================================================================
``open_loop``       torque profile (constant, pulse, chirp, multisine) for identification
``joint_pd``        PD on the hub angle: the rigid-body baseline
``strain_feedback`` PD + root bending-moment feedback g·M₀ (fed by the delay observer); (27)
``passivity_pid``   passive compensator on y_MIR + outer PID on the tip-angle proxy
``lqr``             discrete LQR on the modal model + Kalman filter on encoder and gauges
=================== ===========================================================================

``make_controller(name, model=..., dt=..., delay_s=..., **gains)`` builds one with validated
gains; ``gain_schemas()`` describes every gain model for the server and the web form, with the
named presets (``"paper"``: the paper's delay-free gains, for comparison); ``preset_gains``
gives a preset's full gain set. Model-based estimates (``observer.DelayObserver``) predict over
the rig's transport delay ``delay_s``; ``Controller.linear_form()`` feeds ``controlcore.margins``.
"""

from __future__ import annotations

from typing import Any

from . import joint_pd, lqr, open_loop, passivity_pid, strain_feedback  # noqa: F401 - register
from .base import Controller, Gains, TransferOffset, controller_classes, make_controller, register
from .joint_pd import JointPD, JointPDGains
from .lqr import LQR, LQRGains
from .open_loop import OpenLoop, OpenLoopGains
from .passivity_pid import PassivityPID, PassivityPIDGains, mir_rate_residues
from .strain_feedback import StrainFeedback, StrainFeedbackGains

__all__ = [
    "Controller",
    "Gains",
    "TransferOffset",
    "register",
    "make_controller",
    "controller_classes",
    "gain_schemas",
    "OpenLoop",
    "OpenLoopGains",
    "JointPD",
    "JointPDGains",
    "StrainFeedback",
    "StrainFeedbackGains",
    "PassivityPID",
    "PassivityPIDGains",
    "mir_rate_residues",
    "LQR",
    "LQRGains",
    "preset_gains",
]


def gain_schemas() -> dict[str, dict[str, Any]]:
    """Name → {"description", "schema" (JSON schema of its Gains), "defaults", "presets"}.

    ``presets``: preset name → the full, validated gain set (JSON-ready).
    """
    out: dict[str, dict[str, Any]] = {}
    for name, cls in sorted(controller_classes().items()):
        out[name] = {
            "description": cls.description,
            "schema": cls.Gains.model_json_schema(),
            "defaults": cls.Gains().model_dump(mode="json"),
            "presets": {p: preset_gains(name, p) for p in cls.PRESETS},
        }
    return out


def preset_gains(name: str, preset: str) -> dict[str, Any]:
    """The full gain set of a named preset of controller ``name`` (JSON-ready)."""
    cls = controller_classes()[name]
    if preset not in cls.PRESETS:
        raise KeyError(f"{name} has no preset {preset!r}; choose from {sorted(cls.PRESETS)}")
    return cls.Gains.model_validate(cls.PRESETS[preset]).model_dump(mode="json")
