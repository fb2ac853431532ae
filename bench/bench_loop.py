"""Timing of the 1 kHz control loop (issue 3): thread vs process, idle vs beside busy threads.

For each configuration the loop runs strain feedback on the real-time sim rig for N seconds
(default 60) and reports the period error (cycle start minus its absolute deadline) p50 /
p99 / max, the execution time p50 / p99 and the overruns. "busy" adds two CPU-bound Python
threads to the process that owns the loop (as uvicorn and viser will be). The idle thread
loop with sleep-only pacing is the baseline the others are compared with.

The floor: a process that does nothing but read the clock in a tight loop, pinned where the
server pins the loop, idle and beside the same busy threads. A jump of the clock between two
reads is time this machine did not run it. Where a jump spans two deadlines of a 1 kHz grid, an
ideal loop on that CPU (one that needs no time at all for a cycle) would have started its
cycle after the next deadline: an overrun, whatever its code. Those counts are what "zero
overruns" is up against.

Run:  .venv/bin/python bench/bench_loop.py [--seconds 60] [--write]

Switch storm (issue 13 item 5): ``--switch-storm [--seconds 10] [--switch-hz 100]`` runs the
server's configuration (a loop process on its own CPU, spinning the last 0.3 ms) holding a
sine under LQR, first for ``seconds`` with no commands, then for ``seconds`` while this
process switches controller (LQR designs alternating with strain feedback) ``switch-hz``
times a second, and reports the period error and faults of both windows.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import gc
import multiprocessing as mp
import os
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
from bench_simulate import write_section  # noqa: E402

from controlcore.loop import ControlLoop  # noqa: E402
from controlcore.loop_process import LoopProcess  # noqa: E402
from hw.sim import SimRig  # noqa: E402


def _busy(stop: threading.Event) -> None:
    x = 0
    while not stop.is_set():
        x = (x * 31 + 7) % 1_000_003


@contextlib.contextmanager
def _busy_threads(n: int) -> Iterator[None]:
    """``n`` CPU-bound Python threads in this process for the duration of the block."""
    stop = threading.Event()
    threads = [threading.Thread(target=_busy, args=(stop,), daemon=True) for _ in range(n)]
    for t in threads:
        t.start()
    try:
        yield
    finally:
        stop.set()
        for t in threads:
            t.join()


def _steal_ms() -> float:
    """Time the hypervisor ran something else on this VM's CPUs, all CPUs summed [ms]
    (/proc/stat's steal column, in 10 ms ticks): stalls no guest scheduling can prevent."""
    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()
        return 10.0 * int(fields[8])
    except (OSError, IndexError, ValueError):
        return float("nan")


def _loop_thread(loop: ControlLoop | LoopProcess) -> str:
    """/proc path of the loop's thread: for a LoopProcess the child's thread with the most CPU
    time (it spins)."""
    if not isinstance(loop, LoopProcess):
        return f"/proc/self/task/{loop._thread.native_id}"
    root = f"/proc/{loop._proc.pid}/task"
    tasks = [f"{root}/{t}" for t in os.listdir(root)]
    return max(tasks, key=lambda task: _schedstat(task)[0])


def _schedstat(task: str) -> tuple[int, int]:
    """(run time, run-queue wait) of a thread so far [ns]."""
    try:
        with open(f"{task}/schedstat") as f:
            run_ns, wait_ns, _ = (int(x) for x in f.read().split())
        return run_ns, wait_ns
    except (OSError, ValueError):
        return -1, 0


def _clock_gaps(cpu: int, seconds: float, conn: object) -> None:
    """Child: read the clock in a tight loop on ``cpu``; send every gap over 0.1 ms as
    (start, end) since the first read [s]."""
    os.sched_setaffinity(0, {cpu})
    gc.disable()  # nothing here allocates containers; no collection may pause the probe
    clock = time.perf_counter_ns
    gaps = []
    start = last = clock()
    end = last + int(seconds * 1e9)
    while last < end:
        now = clock()
        if now - last > 100_000:
            gaps.append((last, now))
        last = now
    conn.send([((a - start) * 1e-9, (b - start) * 1e-9) for a, b in gaps])  # type: ignore[attr-defined]


def _floor(busy: bool, seconds: float) -> dict:
    """Stalls a do-nothing process sees on the loop's CPU, the server's threads elsewhere."""
    all_cpus = sorted(os.sched_getaffinity(0))
    cpu = all_cpus[-1]
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe()
    proc = ctx.Process(target=_clock_gaps, args=(cpu, seconds, child), daemon=True)
    steal0 = _steal_ms()
    try:
        os.sched_setaffinity(0, set(all_cpus) - {cpu} or {cpu})
        with _busy_threads(2 * busy):
            proc.start()
            gaps = parent.recv()
            proc.join()
    finally:
        os.sched_setaffinity(0, set(all_cpus))
    period = 1e-3
    return {
        "over_0.5ms": sum(b - a > 0.5e-3 for a, b in gaps),
        "ideal_overruns": sum(int(b // period) - int(a // period) >= 2 for a, b in gaps),
        "longest": max((b - a for a, b in gaps), default=0.0),
        "steal_ms": _steal_ms() - steal0,
    }


def _measure(kind: str, spin_s: float, busy: bool, seconds: float) -> dict:
    all_cpus = os.sched_getaffinity(0)
    if kind == "thread":
        loop = ControlLoop(SimRig(clock="realtime"), spin_s=spin_s)
        loop.start()
    else:
        loop = LoopProcess(
            functools.partial(SimRig, clock="realtime"),
            spin_s=spin_s,
            isolate_cpu=kind == "process, isolated",
        )
    try:
        loop.set_controller("strain_feedback", {"kp": 3.0, "kv": 1.2, "g": 1.0})
        loop.set_reference({"kind": "sine", "amplitude": 0.3, "frequency_hz": 0.5})
        with _busy_threads(2 * busy):
            loop.run()
            before = loop.status().timing
            # Run-queue wait: the time this guest's scheduler kept the loop thread from running.
            task = _loop_thread(loop)
            steal0, wait0 = _steal_ms(), _schedstat(task)[1]
            time.sleep(seconds)  # the benchmark's measuring window, not a synchronisation
            steal, wait = _steal_ms() - steal0, (_schedstat(task)[1] - wait0) / 1e6
            after = loop.status()
    finally:
        loop.shutdown()
        os.sched_setaffinity(0, all_cpus)
    t = after.timing
    return {
        "p50": t["period_error_p50_s"],
        "p99": t["period_error_p99_s"],
        "max": t["period_error_max_s"],
        "exec_p50": t["exec_time_p50_s"],
        "exec_p99": t["exec_time_p99_s"],
        "overruns": t["overruns"] - before["overruns"],
        "cycles": t["cycles"] - before["cycles"],
        "mode": after.mode,
        "steal_ms": steal,
        "wait_ms": wait,
    }


CONFIGS = [
    ("thread, sleep only (baseline)", "thread", 0.0, False),
    ("thread, sleep only, 2 busy threads", "thread", 0.0, True),
    ("thread, spin last 1 ms", "thread", 1e-3, False),
    ("thread, spin last 1 ms, 2 busy threads", "thread", 1e-3, True),
    ("process, spin last 1 ms", "process", 1e-3, False),
    ("process, spin last 1 ms, 2 busy threads in the server", "process", 1e-3, True),
    ("process on its own CPU, spin", "process, isolated", 1e-3, False),
    ("process on its own CPU, spin, 2 busy threads in the server", "process, isolated", 1e-3, True),
]


def _window(loop: LoopProcess, since: int) -> dict:
    """Period error and overruns of the cycles since stats row ``since``."""
    rows, _ = loop._stats.ring.read_since(since)
    pe = np.abs(rows[:, 0])
    return {
        "cycles": len(rows),
        "p50": float(np.percentile(pe, 50)),
        "p99": float(np.percentile(pe, 99)),
        "max": float(pe.max()),
        "exec_p99": float(np.percentile(rows[:, 1], 99)),
        "overruns": int(rows[-1, 3] - rows[0, 3]),
    }


def _switch_storm(seconds: float, switch_hz: float) -> None:
    loop = LoopProcess(functools.partial(SimRig, clock="realtime"), spin_s=3e-4, isolate_cpu=True)
    choices = [("lqr", {"q_theta": 8.0}), ("strain_feedback", {}), ("lqr", {"q_theta": 12.0})]
    try:
        loop.set_controller("lqr", {})
        loop.set_reference({"kind": "sine", "amplitude": 0.3, "frequency_hz": 0.5})
        loop.run()
        print(f"loop CPU: {loop.status().realtime}")
        results = {}
        for label, storm in (("no commands", False), (f"{switch_hz:g} switches/s", True)):
            start = loop._stats.ring.seq
            latencies: list[float] = []
            t_end = time.monotonic() + seconds
            k = 0
            next_at = time.monotonic()
            while time.monotonic() < t_end:
                if storm:
                    name, gains = choices[k % len(choices)]
                    t0 = time.monotonic()
                    loop.set_controller(name, gains)
                    latencies.append(time.monotonic() - t0)
                    k += 1
                    next_at += 1.0 / switch_hz
                    time.sleep(max(0.0, next_at - time.monotonic()))  # the storm's pace
                else:
                    time.sleep(0.05)
            r = results[label] = _window(loop, start)
            st = loop.status()
            faults = [tr for tr in st.transitions if tr["to"] == "FAULT"]
            lat = np.array(latencies) if latencies else np.zeros(1)
            print(
                f"| {label} | {r['cycles']} | {r['p50'] * 1e3:.3f} | {r['p99'] * 1e3:.3f} | "
                f"{r['max'] * 1e3:.2f} | {r['exec_p99'] * 1e3:.3f} | {r['overruns']} | "
                f"{st.mode} {faults[-1]['reason'] if faults else ''} | {k} | "
                f"{np.percentile(lat, 50) * 1e3:.2f} / {np.percentile(lat, 99) * 1e3:.2f} |",
                flush=True,
            )
    finally:
        loop.shutdown()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--write", action="store_true")
    ap.add_argument("--switch-storm", action="store_true")
    ap.add_argument("--switch-hz", type=float, default=100.0)
    args = ap.parse_args()
    if args.switch_storm:
        print(
            "| window | cycles | period error p50 [ms] | p99 [ms] | max [ms] | exec p99 [ms] "
            "| overruns | mode | switches | command p50 / p99 [ms] |\n|---|---|---|---|---|---|"
            "---|---|---|---|"
        )
        _switch_storm(args.seconds, args.switch_hz)
        return
    lines = [
        "| configuration | period error p50 [ms] | p99 [ms] | max [ms] | exec p50 [ms] "
        "| exec p99 [ms] | overruns | p99 vs baseline | loop thread run-queue wait [ms] "
        "| host steal, both CPUs [ms] |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    base = None
    results = {}
    for label, kind, spin, busy in CONFIGS:
        r = _measure(kind, spin, busy, args.seconds)
        results[(kind, busy)] = r
        base = base or r["p99"]
        lines.append(
            f"| {label} | {r['p50'] * 1e3:.3f} | {r['p99'] * 1e3:.3f} | {r['max'] * 1e3:.2f} | "
            f"{r['exec_p50'] * 1e3:.3f} | {r['exec_p99'] * 1e3:.3f} | {r['overruns']} | "
            f"{r['p99'] / base:.2f} | {r['wait_ms']:.1f} | {r['steal_ms']:.0f} |"
        )
        print(lines[-1], flush=True)
    header = (
        f"1 kHz loop, strain feedback on the real-time sim rig, {args.seconds:.0f} s per row, "
        f"2-core machine, {time.strftime('%Y-%m-%d')}. Period error = cycle start − deadline."
    )
    print(header)
    floor_lines = [
        "| probe on the loop's CPU (no loop) | stalls > 0.5 ms | an ideal 1 kHz loop's overruns "
        "| longest stall [ms] | host steal, both CPUs [ms] |",
        "|---|---|---|---|---|",
    ]
    floors = {}
    for label, busy in (("idle", False), ("2 busy threads in the parent", True)):
        f = floors[busy] = _floor(busy, args.seconds)
        floor_lines.append(
            f"| {label} | {f['over_0.5ms']} | {f['ideal_overruns']} | {f['longest'] * 1e3:.2f} | "
            f"{f['steal_ms']:.0f} |"
        )
        print(floor_lines[-1], flush=True)
    idle, loaded = results[("process, isolated", False)], results[("process, isolated", True)]

    def verdict(r: dict, p99_ms: float) -> str:
        ok = r["p99"] * 1e3 <= p99_ms and r["overruns"] == 0
        return (
            f"{'met' if ok else '**not met**'} (p99 {r['p99'] * 1e3:.3f} ms, "
            f"{r['overruns']} overruns, host steal {r['steal_ms']:.0f} ms, loop thread "
            f"run-queue wait {r['wait_ms']:.1f} ms)"
        )

    goals = (
        "Goals (issue 3), the server's configuration (process on its own CPU): idle, p99 ≤ 0.2 "
        f"ms and zero overruns — {verdict(idle, 0.2)}; beside two busy threads, p99 ≤ 0.5 ms "
        f"and zero overruns — {verdict(loaded, 0.5)}. Host steal is the time the hypervisor "
        "ran something else on this VM's CPUs (/proc/stat); the run-queue wait is the time "
        "this guest's own scheduler kept the loop thread waiting (/proc/<pid>/task/<tid>/"
        "schedstat). A stall that neither explains is the guest's; one the steal column "
        "accounts for, while the thread's own wait stays near zero, is the host's."
    )
    guest = max(idle["wait_ms"], loaded["wait_ms"]) < 1.0
    goals += (
        "\n\nWhat the rows show: beside busy Python threads a loop thread is hopeless (the "
        "GIL); spinning the end of each period removes the sleep's overshoot; a process of its "
        "own keeps the spin and the server's threads out of each other's GIL, and the server "
        "runs it pinned to a CPU of its own (`FLEXLAB_LOOP_ISOLATE_CPU`). "
        + (
            "In the last two rows the loop thread never waited for this guest's CPU (run-queue "
            "wait under 1 ms in the minute), so their overruns are stalls from outside the "
            "guest: the hypervisor running other work on this VM's vCPUs."
            if guest
            else "In the last two rows the guest's own scheduler kept the loop thread waiting "
            "too: see the run-queue column."
        )
    )
    f_idle, f_busy = floors[False]["ideal_overruns"], floors[True]["ideal_overruns"]
    goals += (
        f"\n\nThe floor ({args.seconds:.0f} s each, same CPUs): a process that only reads the "
        "clock in a tight loop, pinned where the server pins the loop, was stalled so that an "
        f"ideal 1 kHz loop (no time per cycle) would have overrun {f_idle} times idle and "
        f"{f_busy} times beside the busy threads (longest stalls "
        f"{floors[False]['longest'] * 1e3:.2f} and {floors[True]['longest'] * 1e3:.2f} ms); "
        f"the loop overran {idle['overruns']} and {loaded['overruns']} times in the same two "
        "conditions, in other minutes. A stall shorter than a period still makes a real loop "
        "late when it falls near the end of one. "
        + (
            "Zero overruns therefore needs a CPU that is not taken away (a dedicated core, or "
            "a real-time kernel on bare metal), which this VM did not give."
            if f_idle and f_busy
            else "Where the floor is zero and the loop still overran, a sub-period stall met "
            "the loop's own cycle time, or the overrun is the loop's own."
        )
        + "\n\n"
        + "\n".join(floor_lines)
    )
    print(goals)
    if args.write:
        write_section("Control loop", header + "\n\n" + "\n".join(lines) + "\n\n" + goals)


if __name__ == "__main__":
    main()
