"""A safe excitation experiment for identification: a periodic multisine under a weak hub PD.

The hub is free (no spring holds it), so a zero-mean torque alone still lets the hub drift:
any start-up transient leaves a velocity that the hub's viscous friction (time constant
J_t/b_R ≈ 7.5 s) turns into a rad-sized offset. We therefore run the experiment under a *weak*
joint PD (``joint_pd`` with kp = 0.05 N·m/rad, kd = 0.05 N·m·s/rad: a rigid-body mode near
0.8 rad/s, far below the 2 Hz lower band edge) and inject the excitation through its reference:

    τ = kp (r − θ) + kd (ṙ − θ̇) = e(t) − kp θ − kd θ̇,   with  kp r + kd ṙ = e(t).

``e`` is a random-phase multisine with flat amplitude on every line k/T in [f_min, f_max]
(period T, so each period of the steady state is leakage-free under a rectangular window);
``r`` is computed line by line as E_k/(kp + jω_k kd). The PD holds the hub (the drift guard);
the frequency response is then estimated with ``r`` as the instrument (``frf``), which is
unbiased under the feedback. The first period fades in (raised cosine) and is discarded.

Safety: the peak torque of ``e`` is ``torque_amplitude_nm`` (≤ 1 N·m, the amplitude limit);
before a run ``preflight`` predicts the periodic steady state of hub angle, tip deflection and
torque on the design model and scales the amplitude down until the hub stays within
``hub_guard_rad`` and the tip within ``tip_guard_m`` (a 2× margin for the fade-in transient).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, model_validator

from ..experiment import ExperimentSpec
from ..model import FlexLinkModel
from ..simrig import SimRigConfig

__all__ = ["ExcitationConfig", "Excitation", "design_excitation", "preflight", "experiment_spec"]

FloatArray = npt.NDArray[np.float64]

#: Largest excitation torque peak a request may ask for [N m] (a fifth of the amplifier's 5).
MAX_TORQUE_AMPLITUDE_NM = 1.0
#: The transient of the fade-in may exceed the periodic steady state; keep this much margin.
_GUARD_MARGIN = 2.0


class ExcitationConfig(BaseModel):
    """The identification experiment (SI). Defaults: 6 periods of 10 s, 2–60 Hz, 0.2 N·m."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    f_min_hz: float = Field(2.0, gt=0.0, le=200.0, description="lowest excited line [Hz]")
    f_max_hz: float = Field(60.0, gt=0.0, le=400.0, description="highest excited line [Hz]")
    period_s: float = Field(10.0, ge=1.0, le=60.0, description="multisine period [s]")
    periods: int = Field(6, ge=3, le=60, description="periods run (the first is discarded)")
    torque_amplitude_nm: float = Field(
        0.2, gt=0.0, le=MAX_TORQUE_AMPLITUDE_NM, description="peak excitation torque [N m]"
    )
    hub_guard_rad: float = Field(0.5, gt=0.0, le=3.0, description="largest hub angle [rad]")
    tip_guard_m: float = Field(0.05, gt=0.0, le=0.25, description="largest tip deflection [m]")
    kp: float = Field(0.05, ge=0.0, le=1.0, description="weak hub PD: kp [N m/rad]")
    kd: float = Field(0.05, gt=0.0, le=1.0, description="weak hub PD: kd [N m s/rad]")
    rate_hz: float = Field(1000.0, ge=100.0, le=5000.0, description="loop rate [Hz]")
    phase_seed: int = Field(0, ge=0, description="seed of the multisine's random phases")

    @model_validator(mode="after")
    def _band(self) -> ExcitationConfig:
        if self.f_max_hz <= self.f_min_hz:
            raise ValueError("f_max_hz must be above f_min_hz")
        if self.f_max_hz >= 0.4 * self.rate_hz:
            raise ValueError("f_max_hz must stay below 0.4 × rate_hz")
        if self.f_min_hz * self.period_s < 1.0 - 1e-9:
            raise ValueError("f_min_hz must be at least one line (1/period_s)")
        if self.periods * self.period_s > 600.0:
            raise ValueError("periods × period_s must be at most 600 s")
        return self

    @property
    def duration_s(self) -> float:
        return self.periods * self.period_s

    @property
    def samples_per_period(self) -> int:
        return int(round(self.period_s * self.rate_hz))


@dataclass(frozen=True)
class Excitation:
    """One designed experiment: the reference samples and the torque they inject."""

    config: ExcitationConfig
    t: FloatArray  # [s] sample times, one loop period apart
    reference: FloatArray  # [rad] r, the joint PD's reference
    torque: FloatArray  # [N m] e = kp r + kd ṙ, the injected excitation
    lines: npt.NDArray[np.int64]  # excited DFT lines of one period
    scale: float  # amplitude actually used / asked (< 1: limited by a guard)
    predicted: dict[str, float]  # preflight peaks (steady state) at the used amplitude

    @property
    def frequencies_hz(self) -> FloatArray:
        return self.lines / self.config.period_s


def _lines(cfg: ExcitationConfig) -> npt.NDArray[np.int64]:
    k0 = int(math.ceil(cfg.f_min_hz * cfg.period_s - 1e-9))
    k1 = int(math.floor(cfg.f_max_hz * cfg.period_s + 1e-9))
    return np.arange(k0, k1 + 1, dtype=np.int64)


def _period_waveforms(cfg: ExcitationConfig) -> tuple[FloatArray, FloatArray, np.ndarray]:
    """One period of (e, r) for a unit-peak e, and the lines."""
    n = cfg.samples_per_period
    lines = _lines(cfg)
    rng = np.random.default_rng(cfg.phase_seed)
    spec_e = np.zeros(n // 2 + 1, dtype=complex)
    spec_e[lines] = np.exp(2j * np.pi * rng.random(lines.size))
    w = 2.0 * np.pi * np.fft.rfftfreq(n, 1.0 / cfg.rate_hz)
    spec_r = np.zeros_like(spec_e)
    spec_r[lines] = spec_e[lines] / (cfg.kp + 1j * w[lines] * cfg.kd)
    e = np.fft.irfft(spec_e, n)
    r = np.fft.irfft(spec_r, n)
    peak = float(np.max(np.abs(e)))
    return e / peak, r / peak, lines


def preflight(
    model: FlexLinkModel, cfg: ExcitationConfig, unit_torque: FloatArray
) -> dict[str, float]:
    """Periodic steady-state peaks (hub angle [rad], tip deflection [m], torque [N m]) of the
    design model under the weak PD, for one period of excitation torque ``unit_torque``."""
    n = unit_torque.size
    w = 2.0 * np.pi * np.fft.rfftfreq(n, 1.0 / cfg.rate_hz)
    E = np.fft.rfft(unit_torque)
    s = 1j * w[1:]
    A, B = model.A, model.B
    eye = np.eye(A.shape[0])
    c_hub = model.output_matrix("hub_angle")[0]
    c_tip = model.output_matrix("tip_deflection")[0]
    # (sI − A)⁻¹B for every line; torque u = E − (kp + kd s) θ closes the weak PD.
    x = np.array([np.linalg.solve(si * eye - A, B[:, 0]) for si in s])
    g_hub, g_tip = x @ c_hub, x @ c_tip
    u = E[1:] / (1.0 + (cfg.kp + cfg.kd * s) * g_hub)
    out = {}
    pairs = (("hub_angle_rad", g_hub * u), ("tip_deflection_m", g_tip * u), ("torque_nm", u))
    for name, g in pairs:
        spec = np.concatenate([[0.0], g])
        out[name] = float(np.max(np.abs(np.fft.irfft(spec, n))))
    return out


def design_excitation(cfg: ExcitationConfig, model: FlexLinkModel | None = None) -> Excitation:
    """The multisine, its fade-in, and the amplitude the guards allow on ``model``."""
    model = model or FlexLinkModel(None, 5)
    e1, r1, lines = _period_waveforms(cfg)
    unit = preflight(model, cfg, e1)
    allowed = min(
        cfg.torque_amplitude_nm,
        cfg.hub_guard_rad / (_GUARD_MARGIN * unit["hub_angle_rad"]),
        cfg.tip_guard_m / (_GUARD_MARGIN * unit["tip_deflection_m"]),
    )
    amp = allowed
    n = cfg.samples_per_period
    total = cfg.periods * n
    t = np.arange(total) / cfg.rate_hz
    # Fade in over the first period (discarded anyway) to keep its transient small.
    fade = np.ones(total)
    fade[:n] = 0.5 - 0.5 * np.cos(np.pi * np.arange(n) / n)
    e = amp * np.tile(e1, cfg.periods) * fade
    r = amp * np.tile(r1, cfg.periods) * fade
    return Excitation(
        config=cfg,
        t=t,
        reference=r,
        torque=e,
        lines=lines,
        scale=amp / cfg.torque_amplitude_nm,
        predicted={k: v * amp for k, v in unit.items()},
    )


def experiment_spec(
    exc: Excitation, rig: SimRigConfig | None = None, seed: int | None = None
) -> ExperimentSpec:
    """The ``run_experiment`` spec: weak joint PD, the sampled reference, the rig."""
    cfg = exc.config
    return ExperimentSpec(
        controller={"name": "joint_pd", "gains": {"kp": cfg.kp, "kd": cfg.kd}},
        reference={
            "kind": "sampled",
            "times": exc.t.tolist(),
            "values": exc.reference.tolist(),
        },
        duration_s=cfg.duration_s,
        rate_hz=cfg.rate_hz,
        rig=rig or SimRigConfig(),
        seed=seed,
        name="identification multisine",
    )
