"""Lab 2 — joint PD against strain feedback on the same 1.57 rad step.

Both laws use the same hub gains; strain feedback adds g·M₀ from the root bending moment
estimated from the gauges. Compare settling time, overshoot and the tip's vibration.

    .venv/bin/python docs/labs/lab2_pd_vs_strain.py [--g 1.0] [--quick]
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
    ap.add_argument("--kp", type=float, default=3.0, help="hub angle gain [N m/rad]")
    ap.add_argument("--kv", type=float, default=1.2, help="hub rate gain [N m s/rad]")
    ap.add_argument("--g", type=float, default=1.0, help="strain feedback gain (> -1)")
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    plant = FlexLinkModel(n_modes=6)  # the "real" beam, with modes the controller ignores
    design = FlexLinkModel(n_modes=3)
    duration = 3.0 if args.quick else 5.0
    out = {}
    laws = {
        "joint_pd": make_controller("joint_pd", model=design, kp=args.kp, kd=args.kv),
        "strain_feedback": make_controller(
            "strain_feedback", model=design, kp=args.kp, kv=args.kv, g=args.g
        ),
    }
    for name, ctrl in laws.items():
        res = simulate(plant, ctrl, Step(1.57), duration)
        m = step_metrics(
            res.t, res.tip_angle, 1.57, torque=res.torque, tip_deflection=res.tip_deflection
        )
        out[name] = m.to_dict()
    print(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()
