"""The simulated rig, for hw users: ``SimRig`` and its options live in ``controlcore.simrig``
(so controlcore can run the real loop on one without importing hw); re-exported here so
``hw.sim.SimRig`` and ``hw.make_backend("sim")`` keep working."""

from __future__ import annotations

from controlcore.simrig import ActuatorOptions, MotorOptions, SimRig, SimRigConfig

__all__ = ["SimRig", "ActuatorOptions", "MotorOptions", "SimRigConfig"]
