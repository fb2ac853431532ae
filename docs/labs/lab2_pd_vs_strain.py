"""Lab 2 — joint PD against strain feedback, and where the sampled loop limits g.

Every number comes from the product: ``run_experiment`` (the real control loop on the
simulated rig with its 1 ms transport delay), ``controlcore.analysis.margins`` (the sampled
closed loop's eigenvalues) and, for the API question, ``POST /api/simulate``.

    .venv/bin/python docs/labs/lab2_pd_vs_strain.py compare [--g 1.0] [--duration 3]  # Q1
    .venv/bin/python docs/labs/lab2_pd_vs_strain.py margins [--g -0.3 0 1 3 3.5]     # Q2
    .venv/bin/python docs/labs/lab2_pd_vs_strain.py refused [--url http://127.0.0.1:8000]
    .venv/bin/python docs/labs/lab2_pd_vs_strain.py presets [--duration 1.5]         # Q3

``refused`` without ``--url`` validates the same request body with the server's own request
model (``server.schemas.SimulateRequest``), so it needs no running server.
"""

from __future__ import annotations

import argparse
from typing import Any

from labkit import api_call, gains_of, loop_margins, run_step, show, step_spec

KP, KV = 3.0, 1.2  # the paper's hub gains [N m/rad], [N m s/rad]


def compare(g: float, duration_s: float) -> dict[str, Any]:
    """Q1: joint PD (kp, kd) and strain feedback (kp, kv, g) on the same 1.57 rad step, each
    with the margins of its sampled loop at the rig's 1 ms."""
    laws = {
        "joint_pd": {"kp": KP, "kd": KV},
        "strain_feedback": {"kp": KP, "kv": KV, "g": g},
    }
    return {
        name: {
            **run_step(name, gains, duration_s=duration_s),
            "margins": loop_margins(name, gains),
        }
        for name, gains in laws.items()
    }


def sweep_margins(gs: list[float]) -> dict[str, Any]:
    """Q2: spectral radius and delay margin of strain feedback for each g, both estimates:
    the default observer-fed law at the rig's 1 ms, and the paper's filtered law at 0 ms."""
    out: dict[str, Any] = {}
    for g in gs:
        out[f"g={g:g}"] = {
            "observer_1ms": loop_margins("strain_feedback", {"g": g}, delay_s=1e-3),
            "filtered_0ms": loop_margins(
                "strain_feedback", {"g": g, "estimate": "filtered"}, delay_s=0.0
            ),
        }
    return out


def refused(g: float, url: str | None) -> dict[str, Any]:
    """Q2: what POST /api/simulate answers to a strain-feedback run with this g."""
    body = step_spec("strain_feedback", {"g": g}, duration_s=1.0)
    body.pop("rig")  # POST /api/simulate runs on a copy of the live rig
    if url:
        status, answer = api_call(url, "POST", "/api/simulate", body)
        return {"status": status, "field": answer.get("field"), "message": answer.get("message")}
    from pydantic import ValidationError

    from server.schemas import SimulateRequest

    try:
        SimulateRequest.model_validate(body)
    except ValidationError as exc:
        err = exc.errors()[0]
        field = "controller.gains." + str(err["loc"][-1])
        return {"status": 422, "field": field, "message": f"{field}: {err['msg']}"}
    return {"status": 200, "field": None, "message": "accepted"}


def presets(duration_s: float) -> dict[str, Any]:
    """Q3: strain feedback's "paper" preset and its default gains on the rig (1 ms delay)."""
    out = {}
    for preset in ("paper", "robust"):
        gains = gains_of("strain_feedback", preset)
        out[preset] = {
            "run": run_step("strain_feedback", gains, duration_s=duration_s),
            "margins": loop_margins("strain_feedback", gains),
        }
    return out


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True)
    c = sub.add_parser("compare", help="Q1: joint PD vs strain feedback on a step")
    c.add_argument("--g", type=float, default=1.0, help="strain feedback gain [-]")
    c.add_argument("--duration", type=float, default=3.0, help="[s] of virtual time")
    m = sub.add_parser("margins", help="Q2: sampled-loop margins against g")
    m.add_argument("--g", type=float, nargs="+", default=[-0.3, 0.0, 1.0, 3.0, 3.5])
    r = sub.add_parser("refused", help="Q2: POST /api/simulate with g outside the bounds")
    r.add_argument("--g", type=float, default=-1.2)
    r.add_argument("--url", default=None, help="a running server (default: validate offline)")
    p = sub.add_parser("presets", help="Q3: preset 'paper' vs the defaults at 1 ms delay")
    p.add_argument("--duration", type=float, default=1.5, help="[s] of virtual time")
    args = ap.parse_args(argv)
    if args.command == "compare":
        report = compare(args.g, args.duration)
    elif args.command == "margins":
        report = sweep_margins(args.g)
    elif args.command == "refused":
        report = refused(args.g, args.url)
    else:
        report = presets(args.duration)
    show(report)
    return report


if __name__ == "__main__":
    main()
