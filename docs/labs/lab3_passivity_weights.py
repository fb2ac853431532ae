"""Lab 3 — the passivity-based PID: modal weights, and what the rig's delay does to it.

y_MIR = (R+L)θ − Σ kᵢ qᵢ. Small weights (kᵢ > 0 keeps τ → d/dt y_MIR passive) mostly see the
hub; larger weights put more of the beam's vibration into the controlled output. The second
half reads the sampled loop's margins: the paper's gains, fed by the filtered 3-gauge
estimate, against the default observer-fed design, on the rig's 1 ms transport delay.

    .venv/bin/python docs/labs/lab3_passivity_weights.py weights [--weights 0.25 1 3]   # Q1, Q2
    .venv/bin/python docs/labs/lab3_passivity_weights.py margins [--delays 0 0.5e-3 1e-3] # Q3
    .venv/bin/python docs/labs/lab3_passivity_weights.py modes [--modes 3 5 10]          # Q4
    .venv/bin/python docs/labs/lab3_passivity_weights.py rig-delay --url URL --delay 0.0005

``rig-delay`` changes a running server's sim rig (``PUT /api/model {"delay_s": ...}``, taking
the lease as "lab3") and prints the live controller's margins on it (``GET /api/controller``).
"""

from __future__ import annotations

import argparse
from typing import Any

from labkit import change_rig, gains_of, loop_margins, run_step, show

KEYS = (
    "mode_at_end",
    "settling_time_s",
    "overshoot",
    "peak_tip_deflection_m",
    "peak_hub_angle_rad",
    "peak_torque_nm",
)


def weights(ks: list[float], duration_s: float) -> dict[str, Any]:
    """Q1/Q2: a 1.57 rad step with the default gains and a common modal weight k."""
    rows = {}
    for k in ks:
        run = run_step("passivity_pid", {"modal_weights": [k, k, k]}, duration_s=duration_s)
        rows[f"k={k:g}"] = {key: run[key] for key in KEYS}
    return rows


def delays(ds: list[float]) -> dict[str, Any]:
    """Q3: margins of preset 'paper' and of the defaults, each built for the delay it meets."""
    return {
        preset: {
            f"delay={d * 1e3:g}ms": loop_margins(
                "passivity_pid", gains_of("passivity_pid", preset), delay_s=d
            )
            for d in ds
        }
        for preset in ("paper", "robust")
    }


def modes(ns: list[int]) -> dict[str, Any]:
    """Q4: the same controllers (3-gauge, 3-mode design) on plants with more modes."""
    out: dict[str, Any] = {}
    for n in ns:
        out[f"{n}_modes"] = {
            "paper_0ms": loop_margins(
                "passivity_pid", gains_of("passivity_pid", "paper"), delay_s=0.0, truth_modes=n
            ),
            "robust_1ms": loop_margins("passivity_pid", {}, delay_s=1e-3, truth_modes=n),
        }
    return out


def rig_delay(url: str, delay_s: float) -> dict[str, Any]:
    """Q3 in the console: give the live rig ``delay_s`` [s]; the live controller's margins."""
    changed = change_rig(url, "lab3", delay_s=delay_s)
    controller = changed["controller"]
    margins = {k: v for k, v in (controller.get("margins") or {}).items() if k != "eigenvalues"}
    return {
        "rig_delay_s": (changed["after"].get("actuator") or {}).get("delay_s"),
        "controller": controller.get("name"),
        "estimate": controller.get("gains", {}).get("estimate"),
        "margins": margins,
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True)
    w = sub.add_parser("weights", help="Q1/Q2: sweep a common modal weight")
    w.add_argument("--weights", type=float, nargs="+", default=[0.25, 1.0, 3.0])
    w.add_argument("--duration", type=float, default=2.0, help="[s] of virtual time")
    d = sub.add_parser("margins", help="Q3: paper preset vs defaults against the delay")
    d.add_argument("--delays", type=float, nargs="+", default=[0.0, 0.5e-3, 1e-3], help="[s]")
    m = sub.add_parser("modes", help="Q4: margins with more plant modes")
    m.add_argument("--modes", type=int, nargs="+", default=[3, 5, 10])
    r = sub.add_parser("rig-delay", help="Q3 on a server: set the rig's delay, read margins")
    r.add_argument("--url", required=True, help="a running server, e.g. http://127.0.0.1:8000")
    r.add_argument("--delay", type=float, default=0.0005, help="[s] transport delay")
    args = ap.parse_args(argv)
    if args.command == "rig-delay":
        report = rig_delay(args.url, args.delay)
    elif args.command == "weights":
        report = weights(args.weights, args.duration)
    elif args.command == "margins":
        report = delays(args.delays)
    else:
        report = modes(args.modes)
    show(report)
    return report


if __name__ == "__main__":
    main()
