"""Adopt an identification: fit rig parameters to the identified modes and redesign on them.

``fit_params`` finds the ``FlexLinkParams`` fields (by default hub inertia I_h, Young's
modulus E and tip payload m_p: three unknowns for three frequencies) whose hub-free system
frequencies, on a model with the rig's number of modes, match the identified ωᵢ, weighted by
their standard deviations; then the clamped-free damping ratios ζᵢ that give the identified
system ζᵢ (the hub's viscous friction b_R is kept: it and the ζᵢ cannot be told apart from
three dampings). Standard deviations of the fitted fields come from the Jacobian of ω with
respect to them and the ω covariance.

``redesign`` builds each law on a design model and reports ``controlcore.margins.margins`` on
the plant given (the sim rig's truth, or the adopted model itself on the live rig).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from ..controllers.choice import ControllerChoice
from ..margins import margins
from ..model import FlexLinkModel
from ..params import FlexLinkParams
from .modal import ModalFit, Mode

__all__ = ["AdoptedParams", "fit_params", "redesign", "FIT_FIELDS", "DEFAULT_LAWS"]

#: The fields ``fit_params`` may fit, with their search bounds (SI).
FIT_FIELDS: dict[str, tuple[float, float]] = {
    "hub_inertia": (1e-5, 0.2),
    "youngs_modulus": (20e9, 200e9),
    "payload_mass": (0.0, 1.0),
}
#: The observer-fed default laws and the rigid baseline.
DEFAULT_LAWS = ("strain_feedback", "passivity_pid", "lqr", "joint_pd")


@dataclass(frozen=True)
class AdoptedParams:
    params: FlexLinkParams
    fields: tuple[str, ...]
    std: dict[str, float]
    omega_model: tuple[float, ...]  # [rad/s] the adopted model's system frequencies
    zeta_model: tuple[float, ...]
    max_omega_error_rel: float

    def to_dict(self) -> dict[str, Any]:
        return {
            "params": self.params.to_dict(),
            "fitted": {f: getattr(self.params, f) for f in self.fields},
            "std": dict(self.std),
            "damping_ratios": list(self.params.damping_ratios),
            "omega_model_rad_s": list(self.omega_model),
            "zeta_model": list(self.zeta_model),
            "max_omega_error_rel": self.max_omega_error_rel,
        }


def _modes(params: FlexLinkParams, n_modes: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    ev = np.linalg.eigvals(FlexLinkModel(params, n_modes).A)
    ev = ev[ev.imag > 1e-6]
    ev = ev[np.argsort(ev.imag)][:m]
    return np.abs(ev), -ev.real / np.abs(ev)


def fit_params(
    fit: ModalFit | Sequence[Mode],
    base: FlexLinkParams,
    fields: Sequence[str] = ("hub_inertia", "youngs_modulus", "payload_mass"),
    *,
    n_modes: int = 5,
) -> AdoptedParams:
    """``base`` with ``fields`` and the damping ratios fitted to the identified modes (a fit,
    or its modes: only ω, its standard deviation and ζ are read)."""
    modes = tuple(fit.modes if isinstance(fit, ModalFit) else fit)
    fields = tuple(fields)
    unknown = [f for f in fields if f not in FIT_FIELDS]
    if unknown:
        raise ValueError(f"cannot fit {unknown}; choose from {sorted(FIT_FIELDS)}")
    m = len(modes)
    if len(fields) > m:
        raise ValueError(f"{len(fields)} fields need at least as many modes, have {m}")
    w_id = np.array([md.omega_rad_s for md in modes])
    # A floor of 1e-4 relative: the model's own truncation is not measurement noise.
    s_w = np.maximum([md.omega_std for md in modes], 1e-4 * w_id)
    z_id = np.array([md.zeta for md in modes])
    scale = np.array([max(getattr(base, f), 1e-3 * FIT_FIELDS[f][1]) for f in fields])
    lo = np.array([FIT_FIELDS[f][0] for f in fields]) / scale
    hi = np.array([FIT_FIELDS[f][1] for f in fields]) / scale

    def with_fields(x: np.ndarray, p: FlexLinkParams = base) -> FlexLinkParams:
        return p.replace(**{f: float(v * s) for f, v, s in zip(fields, x, scale, strict=True)})

    def res_w(x: np.ndarray) -> np.ndarray:
        return (_modes(with_fields(x), n_modes, m)[0] - w_id) / s_w

    x0 = np.clip(np.ones(len(fields)), lo, hi)
    if "payload_mass" in fields:
        x0[fields.index("payload_mass")] = 0.01 / scale[fields.index("payload_mass")]
    sol = least_squares(res_w, x0, bounds=(lo, hi), xtol=1e-12, ftol=1e-12)
    fitted = with_fields(sol.x)
    # ζ: the clamped-free ratios that reproduce the identified system dampings.
    def res_z(zr: np.ndarray) -> np.ndarray:
        p = fitted.replace(damping_ratios=tuple(float(v) for v in zr))
        return _modes(p, n_modes, m)[1] / z_id - 1.0

    z0 = np.clip(np.array(base.damping_ratios[:m] + base.damping_ratios[-1:] * m)[:m], 1e-5, 0.5)
    solz = least_squares(res_z, z0, bounds=(0.0, 0.9))
    fitted = fitted.replace(
        damping_ratios=tuple(float(v) for v in solz.x), name="identified (modal fit)"
    )
    J = sol.jac * s_w[:, None] / scale[None, :]  # dω/dfield
    cov_w = np.diag(s_w**2)
    try:
        Jp = np.linalg.pinv(J)
        cov = Jp @ cov_w @ Jp.T
        std = {f: float(math.sqrt(max(cov[i, i], 0.0))) for i, f in enumerate(fields)}
    except np.linalg.LinAlgError:
        std = {f: math.nan for f in fields}
    w_m, z_m = _modes(fitted, n_modes, m)
    return AdoptedParams(
        params=fitted,
        fields=fields,
        std=std,
        omega_model=tuple(float(v) for v in w_m),
        zeta_model=tuple(float(v) for v in z_m),
        max_omega_error_rel=float(np.max(np.abs(w_m / w_id - 1.0))),
    )


def redesign(
    design: FlexLinkParams,
    plant: FlexLinkModel,
    *,
    laws: Sequence[str] = DEFAULT_LAWS,
    rate_hz: float = 1000.0,
    delay_s: float = 1e-3,
    design_modes: int = 3,
) -> dict[str, dict[str, Any]]:
    """Each law (default gains) designed on ``design``; its margins on ``plant``."""
    model = FlexLinkModel(design, design_modes)
    out: dict[str, dict[str, Any]] = {}
    for law in laws:
        ctrl = ControllerChoice(name=law).build(model, 1.0 / rate_hz, delay_s=delay_s)
        mg = margins(plant, ctrl, rate_hz, delay_s).to_dict()
        mg.pop("eigenvalues", None)
        out[law] = mg
    return out
