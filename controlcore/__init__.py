"""controlcore: the flexible link's physics, estimation, controllers and control loop.

Public names (a contract that scripts, the server and the CLI rely on):

- ``FlexLinkParams`` (SI parameters, ``.paper()``), ``FlexLinkModel`` (coupled model),
  ``ClampedFreeModes``
- ``Plant``, ``BatchPlant`` (exact ZOH), ``simulate`` → ``SimResult`` (the fast engine)
- experiments: ``ExperimentSpec``, ``run_experiment`` → ``RunResult``; the simulated rig
  ``SimRig``, ``SimRigConfig``; ``ControllerChoice``
- ``Encoder``, ``StrainGauges``, ``GaugeDecoupler``, ``Estimator``
- ``make_controller``, ``Controller``, ``controller_classes``
- references: ``Step``, ``Ramp``, ``Trapezoid``, ``Sine``, ``Square``, ``Chirp``,
  ``MinimumJerk``, ``Sampled``, ``make_reference``
- ``Supervisor``, ``SafetyLimits``, ``Mode``; ``ControlLoop``, ``LoopProcess``
- ``Measurement``, ``Reading``, ``RefSample``
"""

from __future__ import annotations

from .controllers import Controller, controller_classes, make_controller
from .controllers.choice import ControllerChoice
from .estimation import Estimator, GaugeDecoupler, SingularPlacementError, optimal_gauge_positions
from .experiment import ExperimentSpec, RunResult, run_experiment
from .loop import ControlLoop, LoopCommandError
from .loop_process import LoopProcess
from .model import FlexLinkModel
from .modes import ClampedFreeModes
from .params import FlexLinkParams
from .plant import BatchPlant, Plant
from .references import (
    Chirp,
    MinimumJerk,
    Ramp,
    Sampled,
    Sine,
    Square,
    Step,
    Trapezoid,
    make_reference,
)
from .safety import Mode, SafetyLimits, Supervisor
from .sensors import Encoder, StrainGauges
from .signals import Measurement, Reading, RefSample
from .simrig import SimRig, SimRigConfig
from .simulate import SimResult, simulate

__version__ = "0.1.0"

__all__ = [
    "BatchPlant",
    "Chirp",
    "ClampedFreeModes",
    "ControlLoop",
    "Controller",
    "ControllerChoice",
    "Encoder",
    "Estimator",
    "ExperimentSpec",
    "FlexLinkModel",
    "FlexLinkParams",
    "GaugeDecoupler",
    "LoopCommandError",
    "LoopProcess",
    "Measurement",
    "MinimumJerk",
    "Mode",
    "Plant",
    "Ramp",
    "Reading",
    "RefSample",
    "RunResult",
    "SafetyLimits",
    "Sampled",
    "SimResult",
    "SimRig",
    "SimRigConfig",
    "Sine",
    "SingularPlacementError",
    "Square",
    "Step",
    "StrainGauges",
    "Supervisor",
    "Trapezoid",
    "controller_classes",
    "make_controller",
    "make_reference",
    "optimal_gauge_positions",
    "run_experiment",
    "simulate",
]
