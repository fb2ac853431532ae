"""The paper's Figs. 7–11 rerun in simulation, one function per figure.

Every preset closes the loop with ``controlcore.simulate`` on a 5-mode "truth" plant while the
controller is designed on the 3-mode model (so spill-over of the unmodelled modes is honest),
encoder quantisation included. Each returns ``(metrics, figure, setup)``; :func:`run_preset` in
the package writes the PNG and the metrics JSON.

Fig. 7/8 — the hub on a position servo (PHYSICS.md §4). The paper's FFT peaks 1.98 / 8.6 /
19.07 Hz are neither the clamped-free frequencies (2.57 / 16.1 / 45.2 Hz) nor the hub-free
system ones (9.37 / 21.9 / 47.3 Hz): in that test the motor held the hub, so the hub is an
inertia on a spring. The *servo-held hub* rig used here has the motor rotor added to the hub
inertia (I_h = 0.0125 kg·m²) and a stiff, lightly damped position servo (joint PD,
k = 27 N·m/rad, c = 0.02 N·m·s/rad): its first three modes are 1.95 / 8.81 / 17.6 Hz.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from ..analysis import amplitude_spectrum, find_peaks, step_metrics, tracking_metrics
from ..controllers import make_controller
from ..model import FlexLinkModel
from ..params import FlexLinkParams
from ..references import Sine, Step
from ..simulate import SimResult, simulate

__all__ = [
    "SERVO_HUB_INERTIA",
    "SERVO_STIFFNESS",
    "SERVO_DAMPING",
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
_DESIGN_MODES = 3
_STEP = 1.57  # [rad] the paper's step (Figs. 9 and 11)


@dataclass(frozen=True)
class PresetOutput:
    """What a preset function returns: JSON-ready metrics, a figure and the setup used."""

    metrics: dict[str, Any]
    figure: Figure
    setup: dict[str, Any]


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


def _models(params: FlexLinkParams | None = None) -> tuple[FlexLinkModel, FlexLinkModel]:
    p = params or FlexLinkParams.paper()
    return FlexLinkModel(p, _TRUTH_MODES), FlexLinkModel(p, _DESIGN_MODES)


def _step_figure(res: SimResult, title: str, *, strain_volts: float | None = None) -> Figure:
    fig = Figure(figsize=(8, 8), layout="constrained")
    ax = fig.subplots(3, 1, sharex=True)
    ax[0].plot(res.t, res.reference, "b-", lw=1, label="reference")
    ax[0].plot(res.t, res.tip_angle, "r-", lw=1, label="tip angle")
    ax[0].plot(res.t, res.hub_angle, "k--", lw=0.8, label="hub angle")
    ax[0].set_ylabel("angle [rad]")
    ax[0].legend(loc="lower right")
    ax[0].set_title(title)
    if strain_volts is None:
        ax[1].plot(res.t, res.tip_deflection * 1e3, "r-", lw=1)
        ax[1].set_ylabel("tip deflection [mm]")
    else:
        ax[1].plot(res.t, res.strains[:, 0] * strain_volts, "r-", lw=1)
        ax[1].set_ylabel("gauge 1 output [V]")
    ax[2].plot(res.t, res.torque, "k-", lw=0.8)
    ax[2].set_ylabel("torque [N m]")
    ax[2].set_xlabel("time [s]")
    for a in ax:
        a.grid(True, alpha=0.3)
    return fig


def _servo_run(duration: float) -> tuple[SimResult, dict[str, Any]]:
    params = servo_held_hub_params()
    truth, design = _models(params)
    servo = make_controller("joint_pd", model=design, kp=SERVO_STIFFNESS, kd=SERVO_DAMPING)
    res = simulate(truth, servo, Step(SERVO_STEP), duration)
    setup = {
        "rig": "servo-held hub",
        "hub_inertia_kg_m2": SERVO_HUB_INERTIA,
        "controller": "joint_pd (the position servo)",
        "gains": servo.gains.model_dump(),
        "reference": {"kind": "step", "amplitude": SERVO_STEP},
        "truth_modes": _TRUTH_MODES,
        "design_modes": _DESIGN_MODES,
        "duration_s": duration,
    }
    return res, setup


def fig7_open_loop_bending(duration: float = 10.0) -> PresetOutput:
    """Fig. 7: the beam bending freely while the hub is regulated by a position servo."""
    res, setup = _servo_run(duration)
    tip = res.tip_deflection
    metrics = {
        "peak_tip_deflection_m": float(np.max(np.abs(tip))),
        "tip_deflection_rms_last_second_m": float(np.std(tip[res.t >= res.t[-1] - 1.0])),
        "peak_torque_nm": float(np.max(np.abs(res.torque))),
        "mean_hub_angle_last_second_rad": float(np.mean(res.hub_angle[res.t >= res.t[-1] - 1.0])),
    }
    fig = Figure(figsize=(8, 6), layout="constrained")
    ax = fig.subplots(2, 1, sharex=True)
    ax[0].plot(res.t, res.hub_angle, "k-", lw=1, label="hub angle")
    ax[0].plot(res.t, res.reference, "b--", lw=0.8, label="servo set-point")
    ax[0].set_ylabel("angle [rad]")
    ax[0].legend(loc="lower right")
    ax[0].set_title("Fig. 7 (sim): tip deflection with the hub on a position servo")
    ax[1].plot(res.t, tip * 1e3, "b-", lw=1, label="simulated (5 modes)")
    ax[1].set_ylabel("tip deflection [mm]")
    ax[1].set_xlabel("time [s]")
    for a in ax:
        a.grid(True, alpha=0.3)
    return PresetOutput(metrics, fig, setup)


def _tip_spectrum(res, search_max_hz: float, plot_max_hz: float, title: str):
    """Amplitude spectrum of a run's tip deflection, its three largest peaks below
    ``search_max_hz``, and a semilog figure of it up to ``plot_max_hz`` [Hz]."""
    spec = amplitude_spectrum(res.tip_deflection, res.t[1] - res.t[0], pad=4)
    peaks = find_peaks(
        spec, 3, min_hz=0.5, max_hz=search_max_hz, min_separation_hz=1.0, min_relative_height=1e-5
    )
    fig = Figure(figsize=(8, 4.5), layout="constrained")
    ax = fig.subplots()
    keep = spec.frequencies_hz <= plot_max_hz
    ax.semilogy(spec.frequencies_hz[keep], spec.amplitude[keep] * 1e3, "b-", lw=1)
    for p in peaks:
        ax.annotate(
            f"{p.frequency_hz:.2f} Hz",
            (p.frequency_hz, p.amplitude * 1e3),
            textcoords="offset points",
            xytext=(4, 6),
        )
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("tip deflection amplitude [mm]")
    ax.set_title(title)
    ax.grid(True, alpha=0.3, which="both")
    metrics = {
        "peak_frequencies_hz": [p.frequency_hz for p in peaks],
        "peak_amplitudes_m": [p.amplitude for p in peaks],
    }
    return metrics, fig, ax


def fig8_fft(duration: float = 10.0) -> PresetOutput:
    """Fig. 8: amplitude spectrum of the Fig. 7 tip deflection, with its three peaks."""
    res, setup = _servo_run(duration)
    metrics, fig, ax = _tip_spectrum(
        res, 60.0, 30.0, "Fig. 8 (sim): spectrum, hub on a servo (red dotted: the paper's peaks)"
    )
    metrics["model_frequencies_hz"] = servo_held_hub_frequencies()[:3]
    metrics["frequency_resolution_hz"] = 1.0 / duration
    for f in (1.98, 8.6, 19.07):
        ax.axvline(f, color="r", ls=":", lw=0.8)
    return PresetOutput(metrics, fig, setup)


def fig8_hub_free_fft(duration: float = 10.0) -> PresetOutput:
    """For comparison with Fig. 8: a torque pulse on the free hub shows the system modes."""
    truth, design = _models()
    pulse = make_controller("open_loop", model=design, profile="pulse", amplitude=0.5)
    res = simulate(truth, pulse, None, duration)
    metrics, fig, _ = _tip_spectrum(
        res, 100.0, 60.0, "Hub free (0.5 N m, 50 ms pulse): the system modes, not Fig. 8's"
    )
    metrics["model_frequencies_hz"] = [float(w) / (2 * math.pi) for w in truth.system_omegas[:3]]
    setup = {
        "rig": "paper rig, hub free",
        "controller": "open_loop",
        "gains": pulse.gains.model_dump(),
        "duration_s": duration,
    }
    return PresetOutput(metrics, fig, setup)


def _step_preset(
    name: str, gains: dict[str, Any], title: str, duration: float, *, strain_plot: bool = False
) -> PresetOutput:
    truth, design = _models()
    ctrl = make_controller(name, model=design, **gains)
    res = simulate(truth, ctrl, Step(_STEP), duration)
    sm = step_metrics(
        res.t, res.tip_angle, _STEP, torque=res.torque, tip_deflection=res.tip_deflection
    )
    hub = step_metrics(res.t, res.hub_angle, _STEP)
    metrics = {
        "tip": sm.to_dict(),
        "hub_settling_time_s": hub.settling_time if hub.settled else None,
        "hub_overshoot_percent": hub.overshoot,
    }
    volts = truth.params.strain_to_volts if strain_plot else None
    fig = _step_figure(res, title, strain_volts=volts)
    setup = {
        "controller": name,
        "gains": ctrl.gains.model_dump(),
        "reference": {"kind": "step", "amplitude": _STEP},
        "truth_modes": _TRUTH_MODES,
        "design_modes": _DESIGN_MODES,
        "duration_s": duration,
    }
    return PresetOutput(metrics, fig, setup)


def fig9_passivity_step(duration: float = 4.0) -> PresetOutput:
    """Fig. 9: passivity-based PID, 1.57 rad step, PHYSICS.md §5 SI gains."""
    return _step_preset(
        "passivity_pid", {}, "Fig. 9 (sim): passivity-based PID, 1.57 rad step", duration
    )


def fig10_passivity_sine(duration: float = 20.0) -> PresetOutput:
    """Fig. 10: passivity-based PID tracking y_d = 0.2617 sin(2t), modal weights 3 (the paper's).

    The feed-forward uses the reference's analytic acceleration (β = 0): the paper's β = 0.5 s
    read as a filter time constant would lag 90° at 2 rad/s (see ``passivity_pid``).
    """
    truth, design = _models()
    gains = {"modal_weights": (3.0, 3.0, 3.0), "feedforward": "reference_accel", "beta": 0.0}
    ctrl = make_controller("passivity_pid", model=design, **gains)
    ref = Sine(0.2617, 2.0 / (2.0 * math.pi))
    res = simulate(truth, ctrl, ref, duration)
    t_from = min(10.0, 0.5 * duration)
    tm = tracking_metrics(
        res.t, res.reference, res.tip_angle, frequency_hz=ref.frequency_hz, t_from=t_from
    )
    keep = res.t >= t_from
    metrics = {
        "tracking": tm.to_dict(),
        "phase_lag_deg": math.degrees(tm.phase_lag),
        "error_percent_of_amplitude": 100.0 * tm.max_error / ref.amplitude,
        "peak_tip_deflection_m": float(np.max(np.abs(res.tip_deflection[keep]))),
        "analysed_from_s": t_from,
    }
    fig = _step_figure(res, "Fig. 10 (sim): passivity-based PID tracking 0.2617 sin(2t)")
    setup = {
        "controller": "passivity_pid",
        "gains": ctrl.gains.model_dump(),
        "reference": {"kind": "sine", "amplitude": ref.amplitude, "frequency_hz": ref.frequency_hz},
        "truth_modes": _TRUTH_MODES,
        "design_modes": _DESIGN_MODES,
        "duration_s": duration,
    }
    return PresetOutput(metrics, fig, setup)


def fig11_strain_feedback_step(duration: float = 4.0) -> PresetOutput:
    """Fig. 11: linear strain feedback (kp 3, kv 1.2, g 1), 1.57 rad step; gauge 1 in volts."""
    return _step_preset(
        "strain_feedback",
        {},
        "Fig. 11 (sim): strain feedback, 1.57 rad step",
        duration,
        strain_plot=True,
    )
