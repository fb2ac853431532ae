"""``flexlab map``: a gain map offline, on the default simulated rig → PNG + CSV.

    flexlab map --controller strain_feedback --x kp:0.5:6:64 --y kv:0.1:3:64 --metric settling

An axis is ``gain:lo:hi:n`` (append ``:log`` for log spacing). ``--metric`` picks what the PNG
shows (short names: settling, overshoot, rise, peak_tip, peak_torque, torque_rms,
saturation, spectral_radius, delay_margin; or any ``controlcore.maps.MAP_METRICS`` name); the
CSV holds every metric. Exit codes as ``flexlab``'s: 0 done, 2 bad input.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

__all__ = ["add_parser", "run", "parse_axis", "METRIC_ALIASES"]

METRIC_ALIASES = {
    "settling": "settling_time_s",
    "overshoot": "overshoot_pct",
    "rise": "rise_time_s",
    "peak_tip": "peak_tip_deflection_m",
    "peak_torque": "peak_torque_nm",
    "torque_rms": "torque_rms_nm",
    "saturation": "saturation_fraction",
    "spectral_radius": "spectral_radius",
    "delay_margin": "delay_margin_s",
}


def parse_axis(text: str, which: str) -> tuple[str, float, float, int, bool]:
    """``gain:lo:hi:n[:log]`` → (gain, lo, hi, n, log); ValueError naming ``which``."""
    parts = text.split(":")
    log = len(parts) == 5 and parts[4] == "log"
    if len(parts) not in (4, 5) or (len(parts) == 5 and not log):
        raise ValueError(f"--{which}: expected gain:lo:hi:n[:log], got {text!r}")
    try:
        return parts[0], float(parts[1]), float(parts[2]), int(parts[3]), log
    except ValueError:
        msg = f"--{which}: lo and hi must be numbers and n an integer: {text!r}"
        raise ValueError(msg) from None


def add_parser(sub: Any) -> None:
    p = sub.add_parser("map", help="a gain map offline: stability and metrics over two gains")
    p.add_argument("--controller", required=True, help="control law, e.g. strain_feedback")
    p.add_argument("--gains", default="{}", help="the other gains, as JSON (default: defaults)")
    p.add_argument("--x", required=True, help="x axis gain:lo:hi:n[:log], e.g. kp:0.5:6:64")
    p.add_argument("--y", required=True, help="y axis gain:lo:hi:n[:log], e.g. kv:0.1:3:64")
    p.add_argument("--metric", default="settling", help="metric drawn in the PNG")
    p.add_argument("--amplitude", type=float, default=1.0, help="step amplitude [rad]")
    p.add_argument("--duration", type=float, default=3.0, help="seconds per point")
    p.add_argument("--no-delay-margin", action="store_true", help="skip the delay margin")
    p.add_argument("--out", default="out", help="output directory (default ./out)")
    p.add_argument("--name", help="file stem (default map_<controller>_<x>_<y>)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from controlcore.batch import BatchUnsupported
    from controlcore.maps import MAP_METRICS, gain_map

    from .maps import map_figure

    def die(message: str) -> int:
        print(f"flexlab: error: {message}", file=sys.stderr)
        return 2

    try:
        x = parse_axis(args.x, "x")
        y = parse_axis(args.y, "y")
        gains = json.loads(args.gains)
        if not isinstance(gains, dict):
            raise ValueError("--gains must be a JSON object")
    except (ValueError, json.JSONDecodeError) as exc:
        return die(str(exc))
    metric = METRIC_ALIASES.get(args.metric, args.metric)
    if metric not in MAP_METRICS:
        return die(f"--metric: unknown {args.metric!r}; choose from {sorted(METRIC_ALIASES)}")
    spec = {
        "controller": {"name": args.controller, "gains": gains},
        "reference": {"kind": "step", "amplitude": args.amplitude},
        "duration_s": args.duration,
    }
    bar = None
    if not args.quiet:
        from tqdm import tqdm

        bar = tqdm(total=1.0, desc="gain map", leave=False, file=sys.stderr,
                   bar_format="{l_bar}{bar}| {n:.0%}")  # fmt: skip
    try:
        m = gain_map(
            spec, x[:4], y[:4], log=(x[4], y[4]), delay_margin=not args.no_delay_margin,
            progress=(lambda f: bar.update(f - bar.n)) if bar else None,
        )  # fmt: skip
    except ValidationError as exc:
        first = exc.errors()[0]
        loc = ".".join(str(p) for p in first["loc"])
        return die(f"{loc}: {first['msg']}")
    except (BatchUnsupported, ValueError) as exc:
        return die(str(exc))
    finally:
        if bar is not None:
            bar.close()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = args.name or f"map_{args.controller}_{x[0]}_{y[0]}"
    (out / f"{stem}.png").write_bytes(map_figure(m, metric))
    (out / f"{stem}.csv").write_text(m.to_csv())
    stable = int(m.stable.sum())
    faults = sum(row.count("FAULT") for row in m.mode)
    print(json.dumps({"points": m.stable.size, "stable": stable, "faults": faults,
                      "metric": metric, "png": str(out / f"{stem}.png"),
                      "csv": str(out / f"{stem}.csv")}, indent=2))  # fmt: skip
    return 0
