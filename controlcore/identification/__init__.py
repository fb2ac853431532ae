"""Identification of the rig.

- ``servo``: the paper's FFT test with the hub on a position servo (``fit_servo_rig``).
- ``excitation``: a safe periodic multisine under a weak hub PD (``ExcitationConfig``).
- ``frf``: Ĝ = S_ry/S_ru with coherence and per-line variance (``estimate_frf``).
- ``modal``: ωᵢ, ζᵢ and residues with 95 % intervals (``fit_modes``).
- ``session``: run → FRF → fit → comparison with the design model (``identify``).
"""

from .excitation import Excitation, ExcitationConfig, design_excitation, experiment_spec, preflight
from .frf import FrequencyResponse, estimate_frf
from .modal import Z95, ModalFit, Mode, fit_modes
from .servo import ServoRigFit, fit_servo_rig, servo_frequencies_hz
from .session import (
    Identification,
    IdentificationError,
    analyse_run,
    identify,
    model_residues,
    system_modes,
)

__all__ = [
    "servo_frequencies_hz",
    "fit_servo_rig",
    "ServoRigFit",
    "ExcitationConfig",
    "Excitation",
    "design_excitation",
    "experiment_spec",
    "preflight",
    "FrequencyResponse",
    "estimate_frf",
    "Mode",
    "ModalFit",
    "fit_modes",
    "Z95",
    "Identification",
    "IdentificationError",
    "identify",
    "analyse_run",
    "system_modes",
    "model_residues",
]
