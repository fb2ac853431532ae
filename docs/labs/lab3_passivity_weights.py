"""Lab 3 — tune the passivity-based PID's modal weights kᵢ.

y_MIR = Lθ − Σ kᵢ qᵢ. Small weights (kᵢ > 0 keeps τ → d/dt y_MIR passive) mostly see the hub;
larger weights put more of the beam's vibration into the controlled output. Sweep a common
weight and watch the trade-off the paper's conclusion describes: less vibration, more hub
motion.

    .venv/bin/python docs/labs/lab3_passivity_weights.py [--weights 0.25 0.5 1 2] [--quick]
"""

from __future__ import annotations

import argparse
import json

from controlcore.analysis import step_metrics
from controlcore.controllers import make_controller
from controlcore.model import FlexLinkModel
from controlcore.references import Step
from controlcore.simulate import simulate


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", type=float, nargs="+", default=[0.25, 0.5, 1.0, 2.0])
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    plant = FlexLinkModel(n_modes=6)
    design = FlexLinkModel(n_modes=3)
    duration = 3.0 if args.quick else 5.0
    rows = {}
    for k in args.weights:
        ctrl = make_controller("passivity_pid", model=design, modal_weights=(k, k, k))
        res = simulate(plant, ctrl, Step(1.57), duration)
        m = step_metrics(
            res.t, res.tip_angle, 1.57, torque=res.torque, tip_deflection=res.tip_deflection
        ).to_dict()
        rows[f"k={k:g}"] = {
            key: m[key]
            for key in ("settling_time", "overshoot", "peak_tip_deflection", "peak_torque")
            if key in m
        }
    print(json.dumps(rows, indent=2))
    return rows


if __name__ == "__main__":
    main()
