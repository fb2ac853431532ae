"""Lab 4 — identify the rig, adopt the model, redesign, verify.

The simulated rig carries a tip payload the design model does not know (``--payload``, 50 g by
default). The controllers are designed on the nominal rig; the lab identifies the real one
from a 60 s multisine, fits the rig's parameters to the identified modes, redesigns the laws on
them and checks the result in the sampled-loop margins and in time.

    .venv/bin/python docs/labs/lab4_identify.py identify [--payload 0.05] [--seed 1]  # Q1, Q2
    .venv/bin/python docs/labs/lab4_identify.py adopt [--payload 0.05]                # Q3
    .venv/bin/python docs/labs/lab4_identify.py redesign [--payload 0.05]             # Q4
    .venv/bin/python docs/labs/lab4_identify.py verify [--payload 0.05] [--law lqr]   # Q5

Every command runs the identification again (same seed: same numbers); ``redesign`` and
``verify`` use the parameters ``adopt`` finds.
"""

from __future__ import annotations

import argparse
import functools
import math
from typing import Any

import numpy as np
from labkit import RATE_HZ, show

from controlcore.controllers.choice import ControllerChoice
from controlcore.identification import ExcitationConfig, identify, system_modes
from controlcore.identification.adopt import fit_params, redesign
from controlcore.loop import ControlLoop
from controlcore.model import FlexLinkModel
from controlcore.params import FlexLinkParams
from controlcore.simrig import DEFAULT_TRANSPORT_DELAY_S, SimRigConfig

NOMINAL = FlexLinkParams.paper()
LAWS = ("strain_feedback", "passivity_pid", "lqr")
GAUGE_NOISE_V = 0.005  # [V] rms per gauge: the realistic sim rig of the tests


def _rig(payload: float) -> tuple[FlexLinkParams, SimRigConfig]:
    truth = NOMINAL.replace(payload_mass=payload)
    return truth, SimRigConfig(params=truth, gauge_noise_v=GAUGE_NOISE_V)


@functools.lru_cache(maxsize=4)
def run_identification(payload: float, seed: int) -> Any:
    """The identification of the rig with ``payload`` (cached: every command starts here)."""
    _, rig = _rig(payload)
    return identify(ExcitationConfig(), rig, seed=seed, design=FlexLinkModel(NOMINAL, 3))


def identify_report(payload: float, seed: int) -> dict[str, Any]:
    """Q1/Q2: the modes with 95 % intervals, against the design model and the true rig."""
    ident = run_identification(payload, seed)
    truth, _ = _rig(payload)
    true_modes = system_modes(FlexLinkModel(truth, 5))
    rows = []
    for i, (m, c) in enumerate(zip(ident.fit.modes, ident.comparison, strict=True)):
        lo, hi = m.omega_ci95
        rows.append(
            {
                "mode": i + 1,
                "frequency_hz": m.frequency_hz,
                "frequency_pm95_hz": (hi - lo) / 2 / (2 * math.pi),
                "zeta": m.zeta,
                "zeta_pm95": (m.zeta_ci95[1] - m.zeta_ci95[0]) / 2,
                "design_frequency_hz": c["omega_design"] / (2 * math.pi),
                "design_in_ci95": c["design_in_ci95"],
                "true_frequency_hz": true_modes[i][0] / (2 * math.pi),
                "true_in_ci95": bool(lo <= true_modes[i][0] <= hi),
                "true_zeta": true_modes[i][1],
            }
        )
    return {
        "experiment_s": ident.excitation.config.duration_s,
        "torque_peak_nm": ident.run_meta["torque_peak_nm"],
        "hub_angle_peak_rad": ident.run_meta["hub_angle_peak_rad"],
        "median_coherence_gauges": float(np.median(ident.frf.coherence[1:])),
        "chi2_reduced": ident.fit.chi2_reduced,
        "modes": rows,
    }


def adopt_report(payload: float, seed: int) -> dict[str, Any]:
    """Q3: the rig parameters the modes imply (I_h, E, m_p ± 1σ)."""
    adopted = fit_params(run_identification(payload, seed).fit, NOMINAL)
    return {
        "fitted": {f: getattr(adopted.params, f) for f in adopted.fields},
        "std": adopted.std,
        "nominal": {f: getattr(NOMINAL, f) for f in adopted.fields},
        "true_payload_kg": payload,
        "damping_ratios": list(adopted.params.damping_ratios),
        "max_omega_error_rel": adopted.max_omega_error_rel,
    }


def redesign_report(payload: float, seed: int) -> dict[str, Any]:
    """Q4: spectral radius and margins on the true rig, designed on nominal vs adopted."""
    truth, rig = _rig(payload)
    adopted = fit_params(run_identification(payload, seed).fit, NOMINAL).params
    plant = FlexLinkModel(truth, rig.n_modes)
    keep = ("spectral_radius", "stable", "delay_margin_s", "gain_margin")
    before = redesign(NOMINAL, plant, laws=LAWS, delay_s=DEFAULT_TRANSPORT_DELAY_S)
    after = redesign(adopted, plant, laws=LAWS, delay_s=DEFAULT_TRANSPORT_DELAY_S)
    return {
        law: {
            "nominal_design": {k: before[law][k] for k in keep},
            "adopted_design": {k: after[law][k] for k in keep},
        }
        for law in LAWS
    }


def step_on_truth(
    design: FlexLinkParams, truth: FlexLinkParams, law: str, duration_s: float
) -> dict[str, Any]:
    """A 1.57 rad step by ``law`` designed on ``design``, on the real loop and a sim rig whose
    physics is ``truth`` (5 modes, 1 ms delay, 5 mV gauge noise), in virtual time."""
    rig_cfg = SimRigConfig(params=truth, gauge_noise_v=GAUGE_NOISE_V)
    rig = rig_cfg.build(RATE_HZ, "virtual")
    loop = ControlLoop(
        rig,
        rate_hz=RATE_HZ,
        virtual_time=True,
        model=FlexLinkModel(design, 3),
        ring_seconds=duration_s + 1.0,
        controller=ControllerChoice(name=law).model_dump(),
        reference={"kind": "step", "amplitude": 1.57},
    )
    try:
        loop.run(duration_s)
        loop.run_for(duration_s + 2.0 / RATE_HZ)
        info = loop.run_info()
        start = int(info["start_seq"])
        end = int(info["end_seq"]) if info["end_seq"] is not None else loop.ring.seq
        rows, _ = loop.ring.read_since(start, max_rows=end - start)  # the run's own cycles
        status = loop.status()
        torque = rows[:, loop.schema.index["torque"]]
    finally:
        loop.shutdown()
    tail = torque[-int(0.5 * RATE_HZ) :]
    return {
        "mode_at_end": status.mode,
        "reason": status.reason,
        "duration_run_s": rows.shape[0] / RATE_HZ,
        "tail_torque_rms_nm": float(np.sqrt(np.mean((tail - tail.mean()) ** 2))),
    }


def verify_report(payload: float, seed: int, law: str, duration_s: float) -> dict[str, Any]:
    """Q5: the same step in time, designed on the nominal and on the adopted parameters."""
    truth, _ = _rig(payload)
    adopted = fit_params(run_identification(payload, seed).fit, NOMINAL).params
    return {
        "law": law,
        "nominal_design": step_on_truth(NOMINAL, truth, law, duration_s),
        "adopted_design": step_on_truth(adopted, truth, law, duration_s),
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True)
    for name, text in (
        ("identify", "Q1/Q2: modes ± 95 % vs design and truth"),
        ("adopt", "Q3: fit I_h, E and the payload to the modes"),
        ("redesign", "Q4: margins designed on nominal vs adopted"),
        ("verify", "Q5: a step in time, nominal vs adopted design"),
    ):
        p = sub.add_parser(name, help=text)
        p.add_argument("--payload", type=float, default=0.05, help="[kg] unknown tip payload")
        p.add_argument("--seed", type=int, default=1, help="noise seed of the sim rig")
        if name == "verify":
            p.add_argument("--law", choices=LAWS, default="lqr")
            p.add_argument("--duration", type=float, default=3.0, help="[s] of virtual time")
    args = ap.parse_args(argv)
    if args.command == "identify":
        report = identify_report(args.payload, args.seed)
    elif args.command == "adopt":
        report = adopt_report(args.payload, args.seed)
    elif args.command == "redesign":
        report = redesign_report(args.payload, args.seed)
    else:
        report = verify_report(args.payload, args.seed, args.law, args.duration)
    show(report)
    return report


if __name__ == "__main__":
    main()
