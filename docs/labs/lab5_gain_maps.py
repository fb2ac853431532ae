"""Lab 5 — gain maps: find the stable region, predict three points, run them, compare.

Every number comes from the product: ``controlcore.maps.gain_map`` (the batch engine over a
grid of gains, with the sampled loop's eigenvalues per point), ``controlcore.analysis.margins``
(one controller's loop, for the boundary) and ``run_experiment`` (the real control loop with
its supervisor on the simulated rig, 1 ms transport delay).

    .venv/bin/python docs/labs/lab5_gain_maps.py map [--x kp:0.5:6:12] [--y kd:0.02:1.2:12]
    .venv/bin/python docs/labs/lab5_gain_maps.py boundary [--kp 3] [--lo 0.3] [--hi 0.8]
    .venv/bin/python docs/labs/lab5_gain_maps.py predict --point 3,0.3 --point 3,0.7 ...
    .venv/bin/python docs/labs/lab5_gain_maps.py run --point 3,0.3 --point 3,0.7 ...
"""

from __future__ import annotations

import argparse
import collections
import math
from pathlib import Path
from typing import Any

import numpy as np
from labkit import loop_margins, run_step, show, step_spec

from controlcore.batch import run_batch
from controlcore.maps import gain_map

LAW = "joint_pd"
AMPLITUDE = 1.0  # [rad] the step every point runs
POINTS = ("3,0.3", "3,0.7", "6,0.02")  # inside; just outside |λ| = 1; inside but faults


def _axis(text: str) -> tuple[str, float, float, int]:
    name, lo, hi, n = text.split(":")
    return name, float(lo), float(hi), int(n)


def _num(v: Any) -> float | None:
    return float(v) if v is not None and math.isfinite(float(v)) else None


def make_map(x: str, y: str, duration_s: float, out: str | None) -> dict[str, Any]:
    """Q1: the map of joint PD over kp × kd on the rig (1 ms delay) and its stable region:
    per kp column, the largest stable kd on the grid and the smallest unstable one above it."""
    spec = step_spec(LAW, {}, amplitude_rad=AMPLITUDE, duration_s=duration_s)
    m = gain_map(spec, _axis(x), _axis(y))
    columns = {}
    for ix, kp in enumerate(m.xs):
        st = m.stable[:, ix]
        stable_kd = [float(m.ys[i]) for i in np.nonzero(st)[0]]
        top = stable_kd[-1] if stable_kd else math.inf
        above = [float(m.ys[i]) for i in np.nonzero(~st)[0] if m.ys[i] > top]
        columns[f"kp={kp:.4g}"] = {"last_stable_kd": stable_kd[-1] if stable_kd else None,
                                   "first_unstable_kd": above[0] if above else None}  # fmt: skip
    kinds = collections.Counter(r.split(":")[0].split(" ")[0] for row in m.reason for r in row
                                if r != "run complete")  # fmt: skip
    report = {
        "points": int(m.stable.size),
        "stable_points": int(m.stable.sum()),
        "fault_points": int(sum(row.count("FAULT") for row in m.mode)),
        "fault_kinds": dict(kinds),
        "unstable_but_completing": int(np.sum(~m.stable & np.array(
            [[v == "IDLE" for v in row] for row in m.mode]))),  # fmt: skip
        "columns": columns,
        "fastest_completing_stable": _fastest(m),
    }
    if out:
        from server.maps import map_figure  # the server's figure, as the console's PNG

        path = Path(out)
        path.mkdir(parents=True, exist_ok=True)
        (path / "lab5_map.png").write_bytes(map_figure(m, "settling_time_s"))
        (path / "lab5_map.csv").write_text(m.to_csv())
        report["files"] = [str(path / "lab5_map.png"), str(path / "lab5_map.csv")]
    return report


def _fastest(m: Any) -> dict[str, Any] | None:
    """Q4: the stable point that completes with the shortest settling time."""
    settle = np.where(m.stable & np.array([[v == "IDLE" for v in row] for row in m.mode]),
                      m.metrics["settling_time_s"], np.inf)  # fmt: skip
    iy, ix = np.unravel_index(int(np.argmin(settle)), settle.shape)
    if not math.isfinite(settle[iy, ix]):
        return None
    return {"kp": float(m.xs[ix]), "kd": float(m.ys[iy]),
            "settling_time_s": float(settle[iy, ix]),
            "overshoot": float(m.metrics["overshoot_pct"][iy, ix])}  # fmt: skip


def boundary(kp: float, lo: float, hi: float, tol: float = 1e-4) -> dict[str, Any]:
    """Q1: the kd where joint PD's sampled loop (at kp) leaves the stable region, bisected on
    margins() of one controller: stable at ``lo``, unstable at ``hi``."""
    def stable(kd: float) -> bool:
        return bool(loop_margins(LAW, {"kp": kp, "kd": kd})["stable"])

    if not stable(lo) or stable(hi):
        raise SystemExit(f"need a stable lo and an unstable hi: kd {lo} / {hi}")
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if stable(mid) else (lo, mid)
    return {"kp": kp, "kd_stable_below": lo, "kd_unstable_above": hi,
            "margins_at_edge": loop_margins(LAW, {"kp": kp, "kd": lo})}  # fmt: skip


def _points(texts: list[str]) -> list[dict[str, float]]:
    out = []
    for t in texts:
        kp, kd = (float(v) for v in t.split(","))
        out.append({"kp": kp, "kd": kd})
    return out


def predict(points: list[dict[str, float]], duration_s: float) -> dict[str, Any]:
    """Q2: what the map predicts at each point: linear stability and the run's metrics,
    with the supervisor's verdict."""
    spec = step_spec(LAW, {}, amplitude_rad=AMPLITUDE, duration_s=duration_s)
    b = run_batch(spec, points, supervise=True)
    out = {}
    for i, p in enumerate(points):
        m = b.point_metrics(i)
        lin = loop_margins(LAW, p)
        out[f"kp={p['kp']:g},kd={p['kd']:g}"] = {
            "stable": lin["stable"],
            "spectral_radius": lin["spectral_radius"],
            "mode_at_end": m["mode"],
            "reason": m["reason"],
            "settling_time_s": _num(m["settling_time_s"]),
            "overshoot": _num(m["overshoot_pct"]),
            "peak_tip_deflection_m": _num(m["peak_tip_deflection_m"]),
            "fault_time_s": _num(b.fault_time_s[i]),
        }
    return out


def run(points: list[dict[str, float]], duration_s: float) -> dict[str, Any]:
    """Q3: each point through the real loop, beside the prediction."""
    pred = predict(points, duration_s)
    out = {}
    for p, (key, guess) in zip(points, pred.items(), strict=True):
        got = run_step(LAW, p, amplitude_rad=AMPLITUDE, duration_s=duration_s)
        out[key] = {
            "predicted": guess,
            "measured": {k: got[k] for k in ("mode_at_end", "reason", "settling_time_s",
                                            "overshoot", "peak_tip_deflection_m",
                                            "duration_run_s")},  # fmt: skip
        }
    return out


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True)
    m = sub.add_parser("map", help="Q1: the kp × kd map and its stable region")
    m.add_argument("--x", default="kp:0.5:6:12", help="gain:lo:hi:n")
    m.add_argument("--y", default="kd:0.02:1.2:12", help="gain:lo:hi:n")
    m.add_argument("--duration", type=float, default=3.0, help="[s] per point")
    m.add_argument("--out", default=None, help="write lab5_map.png and .csv here")
    b = sub.add_parser("boundary", help="Q1: the stability edge in kd at one kp, from margins")
    b.add_argument("--kp", type=float, default=3.0)
    b.add_argument("--lo", type=float, default=0.3, help="a stable kd")
    b.add_argument("--hi", type=float, default=0.8, help="an unstable kd")
    for name, text in (("predict", "Q2: the map's prediction at points"),
                       ("run", "Q3: run the points through the real loop, compare")):  # fmt: skip
        p = sub.add_parser(name, help=text)
        p.add_argument("--point", action="append", help="kp,kd (repeat); default three")
        p.add_argument("--duration", type=float, default=3.0, help="[s] of virtual time")
    args = ap.parse_args(argv)
    if args.command == "map":
        report = make_map(args.x, args.y, args.duration, args.out)
    elif args.command == "boundary":
        report = boundary(args.kp, args.lo, args.hi)
    else:
        pts = _points(args.point or list(POINTS))
        report = (predict if args.command == "predict" else run)(pts, args.duration)
    show(report)
    return report


if __name__ == "__main__":
    main()
