"""Cost of each controller's real-time ``update`` (issue 3), with baselines from this process.

Every controller is built with its default gains on the 3-mode paper rig at 1 kHz and called
``N`` times in a plain loop with a realistic Measurement (hub moving, beam bent); the clock is
``time.perf_counter_ns`` around chunks of 100 calls, the best chunk over interleaved repeats (the
cost on an unpreempted core; the median is reported too). The same loop around a bare Python
function ``f(m, r) -> 0.0`` is the baseline, so the ratios stay meaningful on another machine.
The references' ``evaluate`` (also on the real-time path) are measured the same way.

Issue 12: strain feedback and the passivity PID are fed by the delay observer
(``controllers.observer.DelayObserver``: Kalman correction, prediction to the torque's landing
instant, prediction of the next state) instead of the loop estimator's Tustin rates; rows
``estimate=filtered`` are the old path, and the observer's own cycle is timed against the
loop's ``Estimator.update`` in the same process (the ratio is printed). The margin analysis
(``controlcore.margins``, off the real-time path) is timed per call.

Run:  .venv/bin/python bench/bench_controllers.py [--write] [--repeat N]
      (--write updates bench/RESULTS.md; --repeat 5 for one short run)
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from controlcore.controllers import controller_classes, make_controller  # noqa: E402
from controlcore.estimation import Estimator  # noqa: E402
from controlcore.margins import margins  # noqa: E402
from controlcore.model import FlexLinkModel  # noqa: E402
from controlcore.references import Shaped, Sine, Step, Trapezoid  # noqa: E402
from controlcore.shaping import shaper_from_model  # noqa: E402
from controlcore.signals import Measurement, Reading, RefSample  # noqa: E402

N = 5_000
REPEAT = 25
DT = 1e-3


def _measurement() -> Measurement:
    m = Measurement(t=0.0, hub_angle=0.8, hub_rate=2.1, strains=np.array([3e-4, -1e-4, 5e-5]))
    m.modal[:] = [0.05, -0.004, 0.0008]
    m.modal_rate[:] = [0.3, -0.05, 0.01]
    m.tip_deflection = 0.046
    m.tip_angle = 0.846
    m.root_moment = 0.8
    return m


CHUNK = 100  # calls per timed chunk: short enough that most chunks run unpreempted


def _time_update(fn: Callable[[Measurement, RefSample], float], m: Measurement) -> list[float]:
    """Per-call times [µs] of N calls, one value per chunk of CHUNK calls."""
    ref = RefSample(1.57, 0.0, 0.0)
    out = []
    clock = time.perf_counter_ns
    for c in range(N // CHUNK):
        t0 = clock()
        for k in range(c * CHUNK, (c + 1) * CHUNK):
            m.t = k * DT
            fn(m, ref)
        out.append((clock() - t0) / CHUNK / 1e3)
    return out


def _time_evaluate(evaluate: Callable[[float], RefSample], m: Measurement) -> list[float]:
    out = []
    clock = time.perf_counter_ns
    for c in range(N // CHUNK):
        t0 = clock()
        for k in range(c * CHUNK, (c + 1) * CHUNK):
            m.t = k * DT  # the same loop body as for the controllers
            evaluate(m.t)
        out.append((clock() - t0) / CHUNK / 1e3)
    return out


def _time_estimators(model: FlexLinkModel) -> list[tuple[str, Callable]]:
    """The loop's Estimator.update and the delay observer's cycle, same readings."""
    est = Estimator(model, DT)
    ctrl = make_controller("strain_feedback", model=model, dt=DT, delay_s=1e-3)
    obs = ctrl._observer  # type: ignore[attr-defined]
    reading = Reading(t=0.0, hub_angle=0.8, strains=np.array([3e-4, -1e-4, 5e-5]))

    def estimator(m: Measurement, r: RefSample) -> float:
        reading.t = m.t
        return est.update(reading).hub_rate

    def observer(m: Measurement, r: RefSample) -> float:
        obs.correct(m)
        rate = obs.land()[model.n_modes + 1]
        obs.commit(0.1)
        return rate

    return [
        ("Estimator.update (loop estimator: Tustin rates, 3-gauge q)", estimator),
        ("DelayObserver cycle (correct + land + commit, delay 1 ms)", observer),
    ]


def best_times(
    items: list[tuple[str, Callable[[Measurement], list[float]]]],
    repeat: int = REPEAT,
) -> dict[str, tuple[float, float]]:
    """(best, median) time per call [µs] over all chunks of every item, the repeats
    interleaved so that a busy spell of the machine hits all items alike. The best chunk is
    the cost on a quiet core; the median shows what a loaded machine makes of it."""
    chunks: dict[str, list[float]] = {label: [] for label, _ in items}
    m = _measurement()
    for _, run in items:  # warm-up
        run(m)
    for _ in range(repeat):
        for label, run in items:
            chunks[label].extend(run(m))
    return {k: (float(np.min(v)), float(np.median(v))) for k, v in chunks.items()}


def bare(m: Measurement, r: RefSample) -> float:
    return 0.0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--write", action="store_true", help="update bench/RESULTS.md")
    ap.add_argument("--repeat", type=int, default=REPEAT, help="interleaved repeats")
    args = ap.parse_args()
    repeat = max(1, args.repeat)
    model = FlexLinkModel(n_modes=3)
    items: list[tuple[str, Callable[[Measurement], list[float]]]] = [
        ("bare Python call f(m, r) (baseline)", lambda m: _time_update(bare, m))
    ]
    variants: list[tuple[str, dict]] = [(name, {}) for name in sorted(controller_classes())]
    variants += [
        ("open_loop", {"profile": "multisine"}),
        ("strain_feedback", {"variant": "paper_integral"}),
        ("strain_feedback", {"estimate": "filtered"}),
        ("strain_feedback", {"delay_s": 0.001}),
        ("passivity_pid", {"estimate": "filtered"}),
        ("passivity_pid", {"delay_s": 0.001}),
        ("lqr", {"q_integral": 20.0}),
        ("lqr", {"delay_s": 0.002}),
    ]
    for name, gains in variants:
        g = dict(gains)
        delay = g.pop("delay_s", 0.0)
        ctrl = make_controller(name, model=model, dt=DT, delay_s=delay, **g)
        label = name + (
            " (" + ", ".join(f"{k}={v}" for k, v in gains.items()) + ")" if gains else ""
        )
        items.append((label, lambda m, f=ctrl.update: _time_update(f, m)))
    refs = [
        ("Step.evaluate", Step(1.57)),
        ("Sine.evaluate", Sine(0.2617, 0.318)),
        ("Trapezoid.evaluate", Trapezoid(1.57, 2.0, 10.0)),
        ("ZVD-shaped Step.evaluate", Shaped(Step(1.57), shaper_from_model(model, "zvd"))),
    ]
    for label, r in refs:
        items.append((label, lambda m, f=r.evaluate: _time_evaluate(f, m)))
    for label, fn in _time_estimators(model):
        items.append((label, lambda m, f=fn: _time_update(f, m)))
    best = best_times(items, repeat)
    rows = list(best.items())
    base = rows[0][1][0]
    jpd = best["joint_pd"][0]
    lines = [
        "| update | µs per call (best chunk) | median chunk | × bare call | × joint_pd |",
        "|---|---|---|---|---|",
    ]
    for label, (us, med) in rows:
        lines.append(f"| {label} | {us:.2f} | {med:.2f} | {us / base:.1f} | {us / jpd:.2f} |")
    table = "\n".join(lines)
    obs_ratio = (
        best["DelayObserver cycle (correct + land + commit, delay 1 ms)"][0]
        / (best["Estimator.update (loop estimator: Tustin rates, 3-gauge q)"][0])
    )
    sf_ratio = best["strain_feedback"][0] / best["strain_feedback (estimate=filtered)"][0]
    truth = FlexLinkModel(n_modes=5)
    ctrl = make_controller("strain_feedback", model=model, dt=DT, delay_s=1e-3)
    t0 = time.perf_counter()
    for _ in range(3):
        margins(truth, ctrl, 1.0 / DT, 1e-3)
    margins_ms = (time.perf_counter() - t0) / 3 * 1e3
    table += (
        f"\n\nDelay observer cycle / loop estimator update: {obs_ratio:.2f}×; strain feedback "
        f"fed by the observer / by the filtered rate: {sf_ratio:.2f}×. "
        f"controlcore.margins (5-mode rig, 1 ms, with its delay and gain scans; off the "
        f"real-time path): {margins_ms:.0f} ms per call."
    )
    header = (
        f"Default gains, 3-mode rig, 1 kHz; {repeat} interleaved repeats of {N:,} calls, timed "
        f"in chunks of {CHUNK}, loop overhead included. Python {platform.python_version()}, "
        f"numpy {np.__version__}, {platform.machine()}, {time.strftime('%Y-%m-%d')}. "
        "At 1 kHz the cycle budget is 1000 µs. Ratios use the best chunk (a quiet core); the "
        "median column shows the load of the shared machine at the time of the run."
    )
    print(header)
    print(table)
    if args.write:
        write_section("Controllers", header + "\n\n" + table)


def write_section(title: str, body: str) -> None:
    """Replace the '## title' section of bench/RESULTS.md (append it if missing)."""
    path = Path(__file__).with_name("RESULTS.md")
    text = path.read_text() if path.exists() else "# Benchmark results\n"
    head = f"## {title}\n"
    block = f"{head}\n{body}\n"
    at = text.find(head)
    if at < 0:
        text = text.rstrip("\n") + "\n\n" + block
    else:
        nxt = text.find("\n## ", at + len(head))
        rest = "" if nxt < 0 else "\n" + text[nxt + 1 :]
        text = text[:at] + block + rest
    path.write_text(text.rstrip("\n") + "\n")


if __name__ == "__main__":
    main()
