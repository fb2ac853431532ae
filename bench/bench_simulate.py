"""Speed of the offline simulator (issue 2), as ratios against baselines run in this process.

The same 10 s closed loop at 1 kHz with a PD law on the hub (kp = 3 N·m/rad, kd = 1.2 N·m·s/rad,
step to 1.57 rad) on the 3-mode paper rig, run four ways:

1. ``controlcore.simulate`` — exact ZOH plant, encoder + gauges + estimator, discrete PD;
2. ``BatchPlant`` — 1,000 plants (different hub inertias) advanced together, PD vectorised;
3. ``scipy.integrate.solve_ivp`` (RK45, rtol 1e-6) on the continuous closed-loop ODE;
4. python-control ``input_output_response`` on the same closed loop (if installed).

Run:  .venv/bin/python bench/bench_simulate.py [--write]   (--write updates bench/RESULTS.md)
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

from controlcore.model import FlexLinkModel  # noqa: E402
from controlcore.params import FlexLinkParams  # noqa: E402
from controlcore.plant import BatchPlant  # noqa: E402
from controlcore.simulate import simulate  # noqa: E402

KP, KD, TARGET, DURATION, DT = 3.0, 1.2, 1.57, 10.0, 1e-3
ROUNDS = 9


def best_of(fn, repeat: int = 5) -> float:
    """Best wall time [s] of ``repeat`` calls, the garbage collector paused as timeit does."""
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


def run_simulate(model: FlexLinkModel) -> None:
    def pd(t, m):
        return KP * (TARGET - m.hub_angle) - KD * m.hub_rate

    simulate(model, pd, None, DURATION, DT)


def run_batch(models: list[FlexLinkModel]) -> None:
    batch = BatchPlant(models, DT)
    n1 = models[0].n_modes + 1
    lim = models[0].params.torque_limit
    for _ in range(int(DURATION / DT)):
        s = batch.states
        u = np.clip(KP * (TARGET - s[:, 0]) - KD * s[:, n1], -lim, lim)
        batch.step(u)


def run_solve_ivp(model: FlexLinkModel) -> None:
    from scipy.integrate import solve_ivp

    A, b = model.A, model.B[:, 0]
    n1 = model.n_modes + 1
    lim = model.params.torque_limit

    def rhs(t, s):
        u = min(lim, max(-lim, KP * (TARGET - s[0]) - KD * s[n1]))
        return A @ s + b * u

    t_eval = np.arange(0, DURATION, DT)
    solve_ivp(rhs, (0, DURATION), np.zeros(model.n_states), t_eval=t_eval, rtol=1e-6, atol=1e-9)


def run_python_control(model: FlexLinkModel):
    import control as ct

    n1 = model.n_modes + 1
    A, b = model.A, model.B[:, 0]
    lim = model.params.torque_limit

    def updfcn(t, x, u, params):
        tau = min(lim, max(-lim, KP * (u[0] - x[0]) - KD * x[n1]))
        return A @ x + b * tau

    sys_ = ct.nlsys(updfcn, None, inputs=1, outputs=model.n_states, states=model.n_states)
    t = np.arange(0, DURATION, DT)
    return lambda: ct.input_output_response(sys_, t, np.full_like(t, TARGET))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--write", action="store_true", help="update bench/RESULTS.md")
    args = ap.parse_args()
    # One CPU for every row: on this 2-vCPU VM an unpinned single-threaded run that migrates
    # between CPUs took twice as long (18 vs 40 ms), at random, which no ratio survives.
    cpu = max(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpu})
    model = FlexLinkModel(n_modes=3)
    models = [FlexLinkModel(FlexLinkParams(hub_inertia=2.5e-3 + 1e-6 * k), 3) for k in range(1000)]
    run_simulate(model)  # warm-up
    # Interleaved rounds, so that a slow spell of the shared host hits every row alike; each
    # row keeps its best time over all rounds.
    t_sim = t_batch = t_ivp = float("inf")
    for k in range(ROUNDS):
        t_sim = min(t_sim, best_of(lambda: run_simulate(model), repeat=4))
        t_ivp = min(t_ivp, best_of(lambda: run_solve_ivp(model), repeat=1))
        if k % 3 == 0:
            t_batch = min(t_batch, best_of(lambda: run_batch(models), repeat=1))
    try:
        pc = run_python_control(model)
        t_pc = best_of(pc, repeat=1)
    except ImportError:
        t_pc = float("nan")
    steps = int(DURATION / DT)
    rows = [
        (
            "controlcore.simulate (1 plant, sensors + estimator)",
            t_sim,
            DURATION / t_sim,
            steps / t_sim,
        ),
        ("BatchPlant, 1,000 plants", t_batch, DURATION / t_batch * 1000, 1000 * steps / t_batch),
        ("scipy solve_ivp RK45 (1 plant)", t_ivp, DURATION / t_ivp, steps / t_ivp),
        ("python-control input_output_response", t_pc, DURATION / t_pc, steps / t_pc),
    ]
    lines = [
        "| run | wall time [s] | real-time factor | plant-steps/s | vs solve_ivp |",
        "|---|---|---|---|---|",
    ]
    for name, t, rtf, sps in rows:
        lines.append(
            f"| {name} | {t:.4f} | {rtf:,.0f}× | {sps:,.0f} | {sps / (steps / t_ivp):.1f}× |"
        )
    table = "\n".join(lines)
    ivp_rate = steps / t_ivp
    sim_rate, batch_rate = steps / t_sim, 1000 * steps / t_batch

    def verdict(ok: bool) -> str:
        return "met" if ok else "**not met**"

    goals = (
        f"Goals (issue 2): single run ≥ 300× real time — {verdict(DURATION / t_sim >= 300)} "
        f"({DURATION / t_sim:,.0f}×); batch ≥ 1,000,000 plant-steps/s for 1,000 plants — "
        f"{verdict(batch_rate >= 1e6)} ({batch_rate / 1e6:.1f} M); both ≥ 10× solve_ivp — single "
        f"{verdict(sim_rate >= 10 * ivp_rate)} ({sim_rate / ivp_rate:.1f}×), batch "
        f"{verdict(batch_rate >= 10 * ivp_rate)} ({batch_rate / ivp_rate:.0f}×). The timed runs "
        "pause the garbage collector (as timeit does), for every row alike."
    )
    header = (
        f"10 s closed loop at 1 kHz, PD on the hub, 3-mode rig. Best of {ROUNDS} interleaved "
        f"rounds in one process pinned to CPU {cpu}, "
        f"{platform.python_version()}, numpy {np.__version__}, {platform.machine()}, "
        f"{time.strftime('%Y-%m-%d')}."
    )
    print(header)
    print(table)
    print(goals)
    if args.write:
        write_section("Simulation", header + "\n\n" + table + "\n\n" + goals)


def write_section(title: str, body: str) -> None:
    """Replace (or append) the '## title' section of bench/RESULTS.md."""
    path = Path(__file__).with_name("RESULTS.md")
    text = path.read_text() if path.exists() else "# Benchmark results\n"
    start = text.find(f"## {title}\n")
    block = f"## {title}\n\n{body}\n\n"
    if start < 0:
        text = text.rstrip("\n") + "\n\n" + block
    else:
        end = text.find("\n## ", start + 1)
        text = text[:start] + block + (text[end + 1 :] if end >= 0 else "")
    path.write_text(text.rstrip("\n") + "\n")


if __name__ == "__main__":
    main()
