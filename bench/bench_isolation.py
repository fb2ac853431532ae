"""What reaches a pinned 1 kHz loop on this machine, and what keeping its CPU to itself buys.

    .venv/bin/python bench/bench_isolation.py [--seconds 20] [--hogs 3] [--write]

A probe shaped like the loop process (``controlcore.realtime.setup_loop_process``: pinned to
the last CPU, SCHED_FIFO 10 where allowed) sleeps to 0.3 ms before each 1 ms deadline and then
spins to it, and records how late it woke. Three cases, in one run, so the ratios compare like
with like: idle; normal-priority CPU hogs free to run on every CPU; the same hogs kept on the
other CPUs (what ``keep_caller_off``, ``devkit.cpus`` and ``FLEXLAB_ISOLATE_CPU`` do for the
server, the suite and the machine). Also printed: the device interrupts delivered to the
probe's CPU during each case (``/proc/interrupts``) and the steal time (``/proc/stat``).
Other work on the machine counts too: run it on a quiet machine, or read it as that load.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from bench_simulate import write_section  # noqa: E402

from controlcore import realtime  # noqa: E402

PERIOD_S = 1e-3
SPIN_S = 0.3e-3  # the loop process's spin before each deadline


def _probe(cpu: int, seconds: float, out: mp.Queue) -> None:
    achieved = realtime.setup_loop_process(cpu)
    n = int(seconds / PERIOD_S)
    late = np.empty(n)
    deadline = time.perf_counter() + PERIOD_S
    for k in range(n):
        pause = deadline - SPIN_S - time.perf_counter()
        if pause > 0:
            time.sleep(pause)
        while time.perf_counter() < deadline:
            pass
        late[k] = time.perf_counter() - deadline
        deadline += PERIOD_S
        if late[k] > PERIOD_S:  # as the loop does: skip missed deadlines, do not catch up
            deadline += PERIOD_S * int(late[k] / PERIOD_S)
    out.put((achieved, late))


def _hog(cpus: list[int]) -> None:
    os.sched_setaffinity(0, cpus)
    while True:
        pass


def _irqs_on(cpu: int) -> int:
    total = 0
    with open("/proc/interrupts") as f:
        cols = len(f.readline().split())
        for line in f:
            parts = line.split()
            if parts and parts[0].rstrip(":").isdigit() and len(parts) > cols:
                total += int(parts[1 + cpu])
    return total


def _steal(cpu: int) -> tuple[int, int]:
    with open("/proc/stat") as f:
        for line in f:
            if line.startswith(f"cpu{cpu} "):
                vals = [int(v) for v in line.split()[1:]]
                return vals[7], sum(vals[:8])
    return 0, 0


def run_case(name: str, cpu: int, seconds: float, hog_cpus: list[int] | None, hogs: int) -> dict:
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_hog, args=(hog_cpus,), daemon=True) for _ in range(hogs)]
    procs = procs if hog_cpus is not None else []
    for p in procs:
        p.start()
    out: mp.Queue = ctx.Queue()
    irq0, (st0, tot0) = _irqs_on(cpu), _steal(cpu)
    probe = ctx.Process(target=_probe, args=(cpu, seconds, out))
    probe.start()
    achieved, late = out.get(timeout=seconds + 120)
    probe.join(10)
    irqs, (st1, tot1) = _irqs_on(cpu) - irq0, _steal(cpu)
    for p in procs:
        p.kill()
        p.join(5)
    return {
        "case": name,
        "scheduler": achieved["scheduler"],
        "p99_ms": float(np.percentile(late, 99)) * 1e3,
        "max_ms": float(late.max()) * 1e3,
        "over_1ms": int((late > 1e-3).sum()),
        "over_2ms": int((late > 2e-3).sum()),
        "irqs": irqs,
        "steal_pct": 100.0 * (st1 - st0) / max(tot1 - tot0, 1),
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="[s] per case")
    ap.add_argument("--hogs", type=int, default=3, help="normal-priority CPU hogs")
    ap.add_argument("--write", action="store_true", help="write the section of RESULTS.md")
    args = ap.parse_args(argv)
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2:
        raise SystemExit("needs two CPUs")
    cpu, others = cpus[-1], cpus[:-1]
    with open("/proc/loadavg") as f:
        load = f.read().split()[0]
    rows = [
        run_case("idle", cpu, args.seconds, None, 0),
        run_case(f"{args.hogs} hogs free on every CPU", cpu, args.seconds, cpus, args.hogs),
        run_case(f"{args.hogs} hogs kept on the other CPUs", cpu, args.seconds, others, args.hogs),
    ]
    head = (
        "| case | scheduler | lateness p99 [ms] | max [ms] | > 1 ms | > 2 ms "
        "| IRQs on its CPU | steal |"
    )
    lines = [head, "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['case']} | {r['scheduler']} | {r['p99_ms']:.3f} | {r['max_ms']:.2f} | "
            f"{r['over_1ms']} | {r['over_2ms']} | {r['irqs']} | {r['steal_pct']:.1f} % |"
        )
    body = (
        f"`bench/bench_isolation.py --seconds {args.seconds:g} --hogs {args.hogs}` on "
        f"{platform.node()} ({len(cpus)} CPUs, load {load} at the start): a probe shaped like "
        f"the loop process on CPU {cpu}, woken {SPIN_S * 1e3:g} ms early then spinning to each "
        "1 ms deadline.\n\n" + "\n".join(lines)
    )
    print(body)
    if args.write:
        write_section("Loop CPU isolation", body)


if __name__ == "__main__":
    main()
