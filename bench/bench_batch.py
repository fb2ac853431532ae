"""Throughput of the batch engine (issue 25) against single fast runs in this process.

One spec: ``strain_feedback`` (Kalman observer over the rig's delay) on the shipped sim rig
(5 modes, 1 ms transport delay, 4096-count encoder), 1 rad step, 3 s at 1 kHz. N points on a
kp × kv grid (kp 0.5–6 N·m/rad, kv 0.1–3 N·m·s/rad) run three ways:

1. ``run_batch(spec, points)``: the fast engine over N points at once (no supervisor);
2. ``run_batch(..., supervise=True)``: the same plus the supervisor's checks (what maps use);
3. the baseline: ``run_experiment(engine="fast")`` one point at a time, on the delay-free rig
   (the fast engine refuses a delay; the per-step work is the same). A sample of
   ``--singles`` points is timed and the mean scaled to N (running 4096 singles would take
   minutes; each single run costs the same, so the mean is the right scale).

Throughput = closed-loop steps (points × steps) per wall second. Time = best of ``--repeat``.

Run:  .venv/bin/python bench/bench_batch.py [--n 1024 4096] [--write]
"""

from __future__ import annotations

import argparse
import gc
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from controlcore.batch import run_batch  # noqa: E402
from controlcore.experiment import ExperimentSpec, run_experiment  # noqa: E402
from controlcore.maps import gain_map  # noqa: E402

DURATION_S, RATE_HZ = 3.0, 1000.0


def spec(delay: bool) -> ExperimentSpec:
    rig = {} if delay else {"actuator": {"delay_s": 0.0}}
    return ExperimentSpec.model_validate({
        "controller": {"name": "strain_feedback"},
        "reference": {"kind": "step", "amplitude": 1.0},
        "duration_s": DURATION_S, "rate_hz": RATE_HZ, "rig": rig,
    })  # fmt: skip


def grid(n: int) -> list[dict[str, float]]:
    side = int(round(np.sqrt(n)))
    kp, kv = np.meshgrid(np.linspace(0.5, 6.0, side), np.linspace(0.1, 3.0, side))
    return [{"kp": float(a), "kv": float(b)} for a, b in zip(kp.ravel(), kv.ravel(), strict=True)]


def best_of(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        gc.collect()
        gc.disable()
        try:
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        finally:
            gc.enable()
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, nargs="+", default=[1024, 4096])
    ap.add_argument("--singles", type=int, default=16)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--write", action="store_true")
    args = ap.parse_args()
    steps = int(DURATION_S * RATE_HZ)
    plain = spec(delay=False)
    sample = grid(args.singles)

    def singles() -> None:
        for g in sample:
            choice = plain.controller.model_copy(update={"gains": g})
            run_experiment(plain.model_copy(update={"controller": choice}), engine="fast")

    t_single = best_of(singles, 1) / len(sample)
    rows = []
    for n in args.n:
        pts = grid(n)
        n = len(pts)
        for label, sup in (("batch", False), ("batch + supervisor", True)):
            t = best_of(lambda pts=pts, sup=sup: run_batch(spec(True), pts, supervise=sup),
                        args.repeat)  # fmt: skip
            rows.append((n, label, t, n * steps / t, n * t_single / t))
    maps = []
    for dm in (False, True):
        t = best_of(lambda dm=dm: gain_map(spec(True), ("kp", 0.5, 6.0, 64), ("kv", 0.1, 3.0, 64),
                                           delay_margin=dm), args.repeat)  # fmt: skip
        maps.append((dm, t))
    load = os.getloadavg()[0]
    lines = [
        f"single fast run (baseline): {t_single * 1e3:.1f} ms per point "
        f"({steps / t_single:.3g} steps/s), mean of {len(sample)}",
        "| N | engine | time [s] | steps/s | vs N single fast runs |",
        "|---|---|---|---|---|",
    ]
    for n, label, t, sps, ratio in rows:
        lines.append(f"| {n} | {label} | {t:.3f} | {sps:.3g} | {ratio:.0f}x faster |")
    lines += ["", "| 64 × 64 gain map, 3 s step (goal ≤ 3 s) | time [s] |", "|---|---|"]
    for dm, t in maps:
        what = ("every metric incl. the delay margin" if dm
                else "spectral radius + time-domain metrics + end mode")  # fmt: skip
        lines.append(f"| {what} | {t:.2f} |")
    info = (f"Python {platform.python_version()}, numpy {np.__version__}, "
            f"{platform.machine()}, load average {load:.1f}")  # fmt: skip
    print("\n".join(lines))
    print(info)
    if args.write:
        path = Path(__file__).with_name("RESULTS.md")
        text = path.read_text()
        head = "## Batch engine (gain maps)"
        body = (
            f"{head}\n\n"
            "Issue 25's batch engine (`controlcore.batch.run_batch`): strain_feedback with its "
            "Kalman observer on the shipped sim rig (5 modes, 1 ms delay), 1 rad step, 3 s at "
            "1 kHz, N points on a kp × kv grid; baseline: `run_experiment(engine=\"fast\")` one "
            "point at a time in the same process (delay-free rig, the same per-step work), its "
            f"mean scaled to N. Best of {args.repeat}. {info}. `bench/bench_batch.py`.\n\n"
            + "\n".join(lines) + "\n"
        )
        if head in text:
            start = text.index(head)
            nxt = text.find("\n## ", start + len(head))
            text = text[:start] + body + (text[nxt + 1 :] if nxt >= 0 else "")
        else:
            text = text.rstrip("\n") + "\n\n" + body
        path.write_text(text)


if __name__ == "__main__":
    main()
