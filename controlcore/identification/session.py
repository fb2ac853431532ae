"""Identify the rig: excite → frequency response → modal fit → comparison with the design model.

``identify(config, rig)`` runs the excitation on the simulated rig (``run_experiment``,
virtual time, the rig's noise and quantisation) and analyses it; ``analyse_run`` does the
analysis alone, for a run recorded on the live rig with the same ``Excitation``.

The comparison lines the identified modes up with the design model's hub-free system modes
(eigenvalues of ``FlexLinkModel.A``), says whether each design value lies inside the 95 %
interval, and compares residue magnitudes output by output.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..experiment import Engine, RunResult, run_experiment
from ..model import FlexLinkModel
from ..params import FlexLinkParams
from ..simrig import SimRigConfig
from .excitation import Excitation, ExcitationConfig, design_excitation, experiment_spec
from .frf import FrequencyResponse, estimate_frf
from .modal import ModalFit, fit_modes

__all__ = [
    "Identification",
    "IdentificationError",
    "identify",
    "analyse_run",
    "system_modes",
    "model_residues",
]

#: The outputs identified: the encoder and the gauges (their sample names).
HUB = "hub_angle"


class IdentificationError(RuntimeError):
    """The experiment could not be analysed (a FAULT, a guard tripped, no peaks)."""


def system_modes(model: FlexLinkModel) -> list[tuple[float, float]]:
    """(ω [rad/s], ζ) of the model's flexible poles (hub free), ascending."""
    ev = np.linalg.eigvals(model.A)
    ev = ev[ev.imag > 1e-6]
    ev = ev[np.argsort(ev.imag)]
    return [(float(abs(e)), float(-e.real / abs(e))) for e in ev]


def model_residues(model: FlexLinkModel, outputs: tuple[str, ...]) -> dict[str, list[complex]]:
    """Continuous residues of τ → each output at the flexible poles (ascending)."""
    lam, V = np.linalg.eig(model.A)
    W = np.linalg.inv(V)
    order = [k for k in np.argsort(lam.imag) if lam[k].imag > 1e-6]
    rows = {}
    strain = model.output_matrix("strain")
    for name in outputs:
        if name == HUB:
            c = model.output_matrix("hub_angle")[0]
        else:
            c = strain[int(name.split("_")[1])]
        rows[name] = [complex((c @ V[:, k]) * (W[k] @ model.B[:, 0])) for k in order]
    return rows


@dataclass
class Identification:
    """Everything one identification produced (``to_dict`` is the API's result)."""

    excitation: Excitation
    frf: FrequencyResponse
    fit: ModalFit
    design: FlexLinkModel
    run_meta: dict[str, Any] = field(default_factory=dict)
    comparison: list[dict[str, Any]] = field(default_factory=list)

    def compare(self) -> list[dict[str, Any]]:
        """Identified vs design model, mode by mode."""
        dm = system_modes(self.design)
        dres = model_residues(self.design, self.fit.outputs)
        rows = []
        for i, mode in enumerate(self.fit.modes):
            if i >= len(dm):
                break
            w_d, z_d = dm[i]
            lo, hi = mode.omega_ci95
            rows.append(
                {
                    "mode": i + 1,
                    "omega_identified": mode.omega_rad_s,
                    "omega_pm95": mode.omega_ci95[1] - mode.omega_rad_s,
                    "omega_design": w_d,
                    "omega_error_rel": w_d / mode.omega_rad_s - 1.0,
                    "design_in_ci95": bool(lo <= w_d <= hi),
                    "zeta_identified": mode.zeta,
                    "zeta_pm95": mode.zeta_ci95[1] - mode.zeta,
                    "zeta_design": z_d,
                    "residue_ratio": {
                        k: (abs(dres[k][i]) / abs(v) if abs(v) > 0 else None)
                        for k, v in mode.residues.items()
                    },
                }
            )
        self.comparison = rows
        return rows

    def to_dict(self) -> dict[str, Any]:
        f_dense = np.linspace(
            float(self.frf.frequencies_hz[0]), float(self.frf.frequencies_hz[-1]), 600
        )
        fitted = self.fit.response(self.frf.frequencies_hz)
        return {
            "config": self.excitation.config.model_dump(mode="json"),
            "amplitude_scale": self.excitation.scale,
            "torque_amplitude_nm": self.excitation.config.torque_amplitude_nm
            * self.excitation.scale,
            "predicted_peaks": self.excitation.predicted,
            "frf": self.frf.to_dict(),
            "fit": self.fit.to_dict(),
            "fitted": {
                "frequencies_hz": self.frf.frequencies_hz.tolist(),
                "magnitude": np.abs(fitted).tolist(),
                "phase_deg": np.degrees(np.angle(fitted)).tolist(),
                "dense_frequencies_hz": f_dense.tolist(),
                "dense_magnitude": np.abs(self.fit.response(f_dense)).tolist(),
            },
            "comparison": self.comparison or self.compare(),
            "design_params": self.design.params.to_dict(),
            "run": self.run_meta,
        }


def _resolutions(params: FlexLinkParams, n_gauges: int) -> dict[str, float]:
    lsb_v = 2.0 * params.adc_range / 2**params.adc_bits
    out = {HUB: params.encoder_resolution}
    out.update({f"strain_{j}": lsb_v / params.strain_to_volts for j in range(n_gauges)})
    return out


def analyse_run(
    run: RunResult,
    excitation: Excitation,
    *,
    design: FlexLinkModel,
    rig_params: FlexLinkParams,
    delay_s: float,
    n_modes: int = 3,
) -> Identification:
    """FRF and modal fit of a run of ``excitation`` (simulated or recorded on the rig)."""
    cfg = excitation.config
    n_g = sum(1 for name in run.names if name.startswith("strain_"))
    names = (HUB, *(f"strain_{j}" for j in range(n_g)))
    n = cfg.samples_per_period
    total = cfg.periods * n
    if len(run) < total:
        raise IdentificationError(f"the run has {len(run)} samples, the experiment {total}")
    peak = float(np.max(np.abs(run[HUB][:total])))
    if peak > cfg.hub_guard_rad:
        raise IdentificationError(
            f"hub angle reached {peak:.3f} rad, beyond the guard {cfg.hub_guard_rad} rad"
        )
    units = {HUB: "rad/(N m)", **{k: "1/(N m)" for k in names[1:]}}
    frf = estimate_frf(
        run["reference"][:total],
        run["torque"][:total],
        {k: run[k][:total] for k in names},
        rate_hz=cfg.rate_hz,
        samples_per_period=n,
        lines=excitation.lines,
        discard_periods=1,
        resolution=_resolutions(rig_params, n_g),
        units=units,
    )
    try:
        fit = fit_modes(frf, n_modes, delay_s=delay_s, hub_output=HUB)
    except ValueError as exc:
        raise IdentificationError(str(exc)) from exc
    ident = Identification(
        excitation=excitation,
        frf=frf,
        fit=fit,
        design=design,
        run_meta={**run.meta, "hub_angle_peak_rad": peak,
                  "torque_peak_nm": float(np.max(np.abs(run["torque"][:total])))},
    )  # fmt: skip
    ident.compare()
    return ident


def identify(
    config: ExcitationConfig | None = None,
    rig: SimRigConfig | None = None,
    *,
    seed: int | None = None,
    design: FlexLinkModel | None = None,
    engine: Engine = "loop",
    n_modes: int = 3,
    progress: Callable[[float], None] | None = None,
) -> Identification:
    """Run the excitation on the simulated ``rig`` and identify it (see the module doc).

    ``design``: the model to compare with and to size the excitation on (default: the rig's
    own parameters with 3 modes, what the loop designs on).
    """
    cfg = config or ExcitationConfig()
    rig = rig or SimRigConfig()
    params = FlexLinkParams.from_dict(rig.params)
    design = design or FlexLinkModel(params, 3)
    exc = design_excitation(cfg, FlexLinkModel(design.params, 5))
    spec = experiment_spec(exc, rig, seed)
    run = run_experiment(spec, engine=engine, progress=progress)
    if run.meta.get("mode") == "FAULT":
        raise IdentificationError(f"the experiment FAULTed: {run.meta.get('reason')}")
    delay = 0.0 if engine == "fast" else float(rig.actuator.delay_s)
    return analyse_run(
        run, exc, design=design, rig_params=params, delay_s=delay, n_modes=n_modes
    )
