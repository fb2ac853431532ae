"""Identify a rig preset from measured vibration frequencies (PHYSICS.md §4, lab 1).

In the paper's FFT test (Figs. 7–8) the hub is held by a position servo τ = −k θ − c θ̇, so the
beam rings at the frequencies of "hub inertia on a spring + beam", not at the hub-free system
frequencies. ``fit_servo_rig`` finds the hub inertia I_h [kg m²] and servo stiffness k [N m/rad]
whose linear model puts its first modes on the measured peaks, by least squares on the
relative frequency errors (parameters searched in log space so both stay positive).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.optimize import least_squares

from ..model import FlexLinkModel
from ..params import FlexLinkParams

__all__ = ["servo_frequencies_hz", "fit_servo_rig", "ServoRigFit"]


def servo_frequencies_hz(
    params: FlexLinkParams, stiffness: float, damping: float = 0.0, n_modes: int = 5
) -> np.ndarray:
    """Damped natural frequencies [Hz] of the rig with the hub on a servo (ascending)."""
    model = FlexLinkModel(params, n_modes)
    gain = np.zeros((1, model.n_states))
    gain[0, 0], gain[0, model.n_modes + 1] = stiffness, damping
    ev = np.linalg.eigvals(model.A - model.B @ gain)
    return np.sort(np.abs(ev[ev.imag > 1e-9].imag)) / (2.0 * math.pi)


@dataclass(frozen=True)
class ServoRigFit:
    hub_inertia: float  # [kg m^2]
    stiffness: float  # [N m/rad]
    measured_hz: tuple[float, ...]
    predicted_hz: tuple[float, ...]
    max_relative_error: float

    def params(self, base: FlexLinkParams | None = None) -> FlexLinkParams:
        """A rig preset with the identified hub inertia."""
        base = base or FlexLinkParams.paper()
        return base.replace(hub_inertia=self.hub_inertia, name="identified (servo test)")

    def to_dict(self) -> dict:
        return {
            "hub_inertia_kg_m2": self.hub_inertia,
            "stiffness_nm_per_rad": self.stiffness,
            "measured_hz": list(self.measured_hz),
            "predicted_hz": list(self.predicted_hz),
            "max_relative_error": self.max_relative_error,
        }


def fit_servo_rig(
    peaks_hz: npt.ArrayLike,
    base: FlexLinkParams | None = None,
    *,
    damping: float = 0.0,
    n_modes: int = 5,
    initial: tuple[float, float] = (0.01, 20.0),
) -> ServoRigFit:
    """Fit (I_h, k) so the servo-held model's first len(peaks) frequencies match ``peaks_hz``.

    Needs at least two peaks (two unknowns). ``damping`` is the servo's c [N m s/rad].
    """
    peaks = np.sort(np.asarray(peaks_hz, dtype=float))
    if peaks.ndim != 1 or peaks.size < 2 or not np.all(np.isfinite(peaks)) or np.any(peaks <= 0):
        raise ValueError("peaks_hz must hold at least two positive, finite frequencies")
    base = base or FlexLinkParams.paper()

    def residual(x: np.ndarray) -> np.ndarray:
        inertia, k = np.exp(x)
        f = servo_frequencies_hz(base.replace(hub_inertia=inertia), k, damping, n_modes)
        return f[: peaks.size] / peaks - 1.0

    sol = least_squares(residual, np.log(initial), method="lm", xtol=1e-12, ftol=1e-12)
    inertia, k = (float(v) for v in np.exp(sol.x))
    predicted = servo_frequencies_hz(base.replace(hub_inertia=inertia), k, damping, n_modes)
    predicted = predicted[: peaks.size]
    return ServoRigFit(
        hub_inertia=inertia,
        stiffness=k,
        measured_hz=tuple(float(p) for p in peaks),
        predicted_hz=tuple(float(p) for p in predicted),
        max_relative_error=float(np.abs(predicted / peaks - 1).max()),
    )
