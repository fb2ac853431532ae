"""The paper's Figs. 7–11 rerun in simulation, one function per figure.

Every preset is an ``ExperimentSpec`` run through ``controlcore.experiment.run_experiment``
(the real control loop on the sim rig, in virtual time): a 5-mode "truth" plant while the
estimator and controller are designed on the 3-mode model (so spill-over of the unmodelled
modes is honest), encoder quantisation included. Metrics come from the plant's truth
(``true_*`` signals), as the paper's figures show the physical beam. Each returns a
:class:`PresetOutput` (metrics, setup, the run, extra arrays for its figure); drawing is not
done here (``server.plots`` draws them; controlcore imports no matplotlib).

Fig. 7/8 — the hub on a position servo (PHYSICS.md §4). The paper's FFT peaks 1.98 / 8.6 /
19.07 Hz are neither the clamped-free frequencies (2.57 / 16.1 / 45.2 Hz) nor the hub-free
system ones (9.37 / 21.9 / 47.3 Hz): in that test the motor held the hub, so the hub is an
inertia on a spring. The *servo-held hub* rig used here has the motor rotor added to the hub
inertia (I_h = 0.0125 kg·m²) and a stiff, lightly damped position servo (joint PD,
k = 27 N·m/rad, c = 0.02 N·m·s/rad): its first three modes are 1.95 / 8.81 / 17.6 Hz.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..analysis import amplitude_spectrum, find_peaks, step_metrics, tracking_metrics
from ..controllers import preset_gains
from ..experiment import ExperimentSpec, RunResult, run_experiment
from ..model import FlexLinkModel
from ..params import FlexLinkParams

__all__ = [
    "SERVO_HUB_INERTIA",
    "SERVO_STIFFNESS",
    "SERVO_DAMPING",
    "SERVO_STEP",
    "PresetOutput",
    "SPECS",
    "servo_held_hub_params",
    "servo_held_hub_frequencies",
    "fig7_open_loop_bending",
    "fig8_fft",
    "fig8_hub_free_fft",
    "fig9_passivity_step",
    "fig10_passivity_sine",
    "fig11_strain_feedback_step",
]

#: Hub + motor rotor inertia of the servo-held test [kg m²] (PHYSICS.md §4: 0.0125–0.014).
SERVO_HUB_INERTIA = 0.0125
#: Position-servo stiffness [N m/rad] (PHYSICS.md §4: 24–27).
SERVO_STIFFNESS = 27.0
#: Position-servo damping [N m s/rad]: light, so the beam rings as in Fig. 7.
SERVO_DAMPING = 0.02
#: Hub step commanded to the servo in Fig. 7 [rad]: gives the paper's ≈ 150 mm deflection.
SERVO_STEP = 0.13

_TRUTH_MODES = 5
_STEP = 1.57  # [rad] the paper's step (Figs. 9 and 11)
#: Fig. 10's law: modal weights 3 (the paper's) and the reference's own acceleration as the
#: feed-forward (β = 0). The default ``filtered_reference`` with β = 0.5 s turns J_t·θ̈_d into
#: J_t·(s/(βs+1))²θ_d, at 2 rad/s twice too small and 90° early: the tip then tracks 0.2617
#: rad with a gain of 1.23 (0.32 rad peaks), the issue-14 finding.
FIG10_GAINS: dict[str, Any] = {
    "modal_weights": [3.0, 3.0, 3.0],
    "feedforward": "reference_accel",
    "beta": 0.0,
}
_FIG10_REFERENCE = {"kind": "sine", "amplitude": 0.2617, "frequency_hz": 1.0 / math.pi}


def servo_held_hub_params(base: FlexLinkParams | None = None) -> FlexLinkParams:
    """The rig of the Fig. 7/8 test: hub inertia with the motor rotor (0.0125 kg·m²)."""
    base = base if base is not None else FlexLinkParams.paper()
    return base.replace(hub_inertia=SERVO_HUB_INERTIA, name="servo-held hub (Fig. 7/8)")


def servo_held_hub_frequencies(
    n_modes: int = _TRUTH_MODES,
    *,
    stiffness: float = SERVO_STIFFNESS,
    damping: float = SERVO_DAMPING,
    params: FlexLinkParams | None = None,
) -> list[float]:
    """Frequencies [Hz] of the beam with the hub on the servo τ = −kθ − cθ̇ (linear model)."""
    model = FlexLinkModel(params or servo_held_hub_params(), n_modes)
    K = np.zeros((1, model.n_states))
    K[0, 0], K[0, model.n_modes + 1] = stiffness, damping
    ev = np.linalg.eigvals(model.A - model.B @ K)
    ev = ev[ev.imag > 0]
    return sorted(float(abs(e)) / (2.0 * math.pi) for e in ev)


def _spec(
    controller: dict[str, Any], reference: dict[str, Any], duration: float, **rig
) -> ExperimentSpec:
    return ExperimentSpec.model_validate(
        {
            "controller": controller,
            "reference": reference,
            "duration_s": duration,
            "rig": {"n_modes": _TRUTH_MODES, **rig},
        }
    )


#: The experiments behind the presets (and ``flexlab simulate --preset``), by name. The
#: duration is each one's default; a preset run may shorten it.
SPECS: dict[str, ExperimentSpec] = {
    "servo_step": _spec(
        {"name": "joint_pd", "gains": {"kp": SERVO_STIFFNESS, "kd": SERVO_DAMPING}},
        {"kind": "step", "amplitude": SERVO_STEP},
        10.0,
        params={"hub_inertia": SERVO_HUB_INERTIA, "name": "servo-held hub (Fig. 7/8)"},
        # The paper's position servo is the drive's own local loop, not one through our DAQ
        # path: no transport delay (its 27 N·m/rad, lightly damped, would ring out at 1 ms).
        actuator={"delay_s": 0.0},
    ),
    "hub_free_pulse": _spec(
        {"name": "open_loop", "gains": {"profile": "pulse", "amplitude": 0.5}},
        {"kind": "step", "amplitude": 0.0},
        10.0,
    ),
    "strain_feedback_step": _spec(
        {"name": "strain_feedback", "gains": {"kp": 3.0, "kv": 1.2, "g": 1.0}},
        {"kind": "step", "amplitude": _STEP},
        3.0,
    ),
    "joint_pd_step": _spec({"name": "joint_pd"}, {"kind": "step", "amplitude": _STEP}, 3.0),
    "passivity_pid_step": _spec(
        {"name": "passivity_pid"}, {"kind": "step", "amplitude": _STEP}, 4.0
    ),
    "passivity_pid_sine": _spec(
        {"name": "passivity_pid", "gains": FIG10_GAINS}, _FIG10_REFERENCE, 20.0
    ),
    "lqr_step": _spec({"name": "lqr"}, {"kind": "step", "amplitude": _STEP}, 3.0),
}


@dataclass(frozen=True)
class PresetOutput:
    """What a preset function returns: JSON-ready metrics, the setup, the run and any extra
    arrays its figure needs (e.g. a spectrum)."""

    metrics: dict[str, Any]
    setup: dict[str, Any]
    result: RunResult
    extras: dict[str, Any] = field(default_factory=dict)


def _rig_summary(spec: ExperimentSpec) -> dict[str, Any]:
    """Which rig produced a figure: transport delay, encoder, gauge noise."""
    return {
        "delay_s": spec.rig.actuator.delay_s,
        "encoder_counts_per_rev": spec.rig.params["encoder_counts_per_rev"],
        "gauge_noise_v": spec.rig.gauge_noise_v,
    }


def _run_spec(spec: ExperimentSpec, name: str) -> RunResult:
    res = run_experiment(spec)
    if res.meta["mode"] != "IDLE":
        raise RuntimeError(f"preset run {name!r} ended in {res.meta['mode']}: {res.meta['reason']}")
    return res


def _run(name: str, duration: float) -> tuple[RunResult, dict[str, Any]]:
    spec = SPECS[name].model_copy(update={"duration_s": duration})
    res = _run_spec(spec, name)
    setup = {
        "experiment": name,
        "spec": spec.model_dump(mode="json"),
        "controller": spec.controller.name,
        "gains": res.meta["controller"]["gains"],
        "reference": spec.reference.model_dump(mode="json"),
        "truth_modes": spec.rig.n_modes,
        "design_modes": res.meta["design_modes"],
        "rig": _rig_summary(spec),
        "engine": res.meta["engine"],
        "duration_s": duration,
    }
    return res, setup


def _paper_gains_run(name: str, duration: float) -> tuple[RunResult, dict[str, Any]]:
    """The same experiment with the law's paper-faithful gain preset (the paper's own,
    delay-free loop: ``estimate="filtered"``) on the rig without transport delay, for the
    paper-vs-simulation table beside the robust default gains."""
    base = SPECS[name]
    gains = {**preset_gains(base.controller.name, "paper"), **base.controller.gains}
    spec = base.model_copy(
        update={
            "duration_s": duration,
            "controller": base.controller.model_copy(update={"gains": gains}),
            "rig": base.rig.updated({"delay_s": 0.0}),
        }
    )
    res = _run_spec(ExperimentSpec.model_validate(spec.model_dump()), name)
    return res, {"gains": res.meta["controller"]["gains"], "rig": _rig_summary(spec)}


def fig7_open_loop_bending(duration: float = 10.0) -> PresetOutput:
    """Fig. 7: the beam bending freely while the hub is regulated by a position servo."""
    res, setup = _run("servo_step", duration)
    setup["rig_name"] = "servo-held hub"
    tip = res["true_tip_deflection"]
    last = res.t >= res.t[-1] - 1.0
    metrics = {
        "peak_tip_deflection_m": float(np.max(np.abs(tip))),
        "tip_deflection_rms_last_second_m": float(np.std(tip[last])),
        "peak_torque_nm": float(np.max(np.abs(res["torque"]))),
        "mean_hub_angle_last_second_rad": float(np.mean(res["true_hub_angle"][last])),
    }
    return PresetOutput(metrics, setup, res)


def _tip_spectrum(res: RunResult, search_max_hz: float) -> tuple[dict[str, Any], dict[str, Any]]:
    """Amplitude spectrum of a run's true tip deflection and its three largest peaks below
    ``search_max_hz`` [Hz]: (metrics, extras for the figure)."""
    spec = amplitude_spectrum(res["true_tip_deflection"], res.t[1] - res.t[0], pad=4)
    peaks = find_peaks(
        spec, 3, min_hz=0.5, max_hz=search_max_hz, min_separation_hz=1.0, min_relative_height=1e-5
    )
    metrics = {
        "peak_frequencies_hz": [p.frequency_hz for p in peaks],
        "peak_amplitudes_m": [p.amplitude for p in peaks],
    }
    return metrics, {"spectrum": spec, "peaks": peaks}


def fig8_fft(duration: float = 10.0) -> PresetOutput:
    """Fig. 8: amplitude spectrum of the Fig. 7 tip deflection, with its three peaks."""
    res, setup = _run("servo_step", duration)
    metrics, extras = _tip_spectrum(res, 60.0)
    metrics["model_frequencies_hz"] = servo_held_hub_frequencies()[:3]
    metrics["frequency_resolution_hz"] = 1.0 / duration
    extras.update(plot_max_hz=30.0, paper_peaks_hz=[1.98, 8.6, 19.07])
    return PresetOutput(metrics, setup, res, extras)


def fig8_hub_free_fft(duration: float = 10.0) -> PresetOutput:
    """For comparison with Fig. 8: a torque pulse on the free hub shows the system modes."""
    res, setup = _run("hub_free_pulse", duration)
    metrics, extras = _tip_spectrum(res, 100.0)
    truth = FlexLinkModel(FlexLinkParams.paper(), _TRUTH_MODES)
    metrics["model_frequencies_hz"] = [float(w) / (2 * math.pi) for w in truth.system_omegas[:3]]
    extras.update(plot_max_hz=60.0, paper_peaks_hz=[])
    setup["rig_name"] = "paper rig, hub free"
    return PresetOutput(metrics, setup, res, extras)


def _step_of(res: RunResult) -> dict[str, Any]:
    sm = step_metrics(
        res.t, res["true_tip_angle"], _STEP,
        torque=res["torque"], tip_deflection=res["true_tip_deflection"],
    )  # fmt: skip
    hub = step_metrics(res.t, res["true_hub_angle"], _STEP)
    return {
        "tip": sm.to_dict(),
        "hub_settling_time_s": hub.settling_time if hub.settled else None,
        "hub_overshoot_percent": hub.overshoot,
    }


def _step_preset(name: str, duration: float) -> PresetOutput:
    res, setup = _run(name, duration)
    metrics = _step_of(res)
    paper, paper_setup = _paper_gains_run(name, duration)
    metrics["paper_gains"] = {**_step_of(paper), **paper_setup}
    return PresetOutput(metrics, setup, res)


def fig9_passivity_step(duration: float = 4.0) -> PresetOutput:
    """Fig. 9: passivity-based PID, 1.57 rad step, PHYSICS.md §5 SI gains (default, robust
    estimate); ``paper_gains``: the paper-faithful preset on a delay-free rig."""
    return _step_preset("passivity_pid_step", duration)


def fig10_passivity_sine(duration: float = 20.0) -> PresetOutput:
    """Fig. 10: passivity-based PID tracking y_d = 0.2617 sin(2t), modal weights 3 (the paper's).

    The feed-forward uses the reference's analytic acceleration (β = 0): the paper's β = 0.5 s
    read as a filter time constant would lag 90° at 2 rad/s (see ``passivity_pid``). The same
    spec is ``flexlab simulate --preset passivity_pid_sine`` (``SPECS``). ``paper_gains``:
    the same with the paper-faithful gain preset on a delay-free rig.
    """
    res, setup = _run("passivity_pid_sine", duration)
    metrics = _sine_of(res, duration)
    paper, paper_setup = _paper_gains_run("passivity_pid_sine", duration)
    metrics["paper_gains"] = {**_sine_of(paper, duration), **paper_setup}
    return PresetOutput(metrics, setup, res)


def _sine_of(res: RunResult, duration: float) -> dict[str, Any]:
    freq = _FIG10_REFERENCE["frequency_hz"]
    amplitude = _FIG10_REFERENCE["amplitude"]
    t_from = min(10.0, 0.5 * duration)
    tm = tracking_metrics(
        res.t, res["reference"], res["true_tip_angle"], frequency_hz=freq, t_from=t_from
    )
    keep = res.t >= t_from
    return {
        "tracking": tm.to_dict(),
        "phase_lag_deg": math.degrees(tm.phase_lag),
        "error_percent_of_amplitude": 100.0 * tm.max_error / amplitude,
        "peak_tip_deflection_m": float(np.max(np.abs(res["true_tip_deflection"][keep]))),
        "analysed_from_s": t_from,
    }


def fig11_strain_feedback_step(duration: float = 4.0) -> PresetOutput:
    """Fig. 11: linear strain feedback (kp 3, kv 1.2, g 1), 1.57 rad step; gauge 1 in volts."""
    out = _step_preset("strain_feedback_step", duration)
    rig_params = FlexLinkParams.from_dict(dict(out.result.meta["rig"]["params"]))
    out.extras["strain_volts"] = rig_params.strain_to_volts
    return out
