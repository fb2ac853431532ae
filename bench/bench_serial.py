"""Serial path benchmark: the real driver, pyserial, a pty and the emulated board.

1. Round trip per cycle, COMMAND out → the SAMPLE echoing it back, p50/p99:
   - *lockstep* board (ticks the moment a COMMAND arrives): the pure link round trip through
     SerialRig, the pty and the emulator process;
   - *streaming* board at 1 kHz (ticks on its own clock): what a control loop sees, the link
     plus the wait for the board's next tick (0..1 period).
   Also the host cost of one cycle, ``read()`` + ``write()``.
2. The highest loop rate the serial path sustains: ControlLoop (real time, joint PD holding
   position) over SerialRig at each rate the emulator offers, 2 s each; sustained means no
   loop overrun, no stale reading, no lost or corrupted frame and no FAULT. Run with the
   loop thread at normal priority, then SCHED_FIFO where allowed (``--no-fifo`` skips it).

    .venv/bin/python bench/bench_serial.py [--seconds 2] [--write-results]

With ``--write-results`` the figures replace the "## Serial path" section of bench/RESULTS.md.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "hw"))  # the emulator child-process handle

from hw_testkit import EmulatorProcess  # noqa: E402

from controlcore.loop import ControlLoop  # noqa: E402
from controlcore.safety import Mode  # noqa: E402
from hw.emulator import EMULATOR_RATES_HZ  # noqa: E402
from hw.serial_rig import SerialRig  # noqa: E402

RESULTS = ROOT / "bench" / "RESULTS.md"
SECTION = "## Serial path"


def percentiles(x: list[float]) -> tuple[float, float, float]:
    a = np.asarray(x) * 1e6
    return float(np.percentile(a, 50)), float(np.percentile(a, 99)), float(a.max())


def round_trips(link: Path, clock: str, rate_hz: int, n: int) -> dict[str, tuple]:
    args = ("--clock", "lockstep") if clock == "lockstep" else ()
    with EmulatorProcess(link, rate_hz=rate_hz, args=args) as emu:
        rig = SerialRig(emu.port, rate_hz=rate_hz)
        rig.configure()
        rig.activate()
        rtts, costs = [], []
        for k in range(n + 50):
            t0 = time.perf_counter()
            rig.read()
            rig.write(0.0)
            t1 = time.perf_counter()
            sent = time.perf_counter()
            got = rig.wait_echo(0.5)
            back = time.perf_counter()
            if got is None:
                raise RuntimeError("no echo within 0.5 s")
            if k >= 50:  # warm-up excluded
                rtts.append(back - sent)
                costs.append(t1 - t0)
            if clock != "lockstep":
                time.sleep(0.0005)  # off the tick phase, like a loop's own period would be
        rig.close()
    return {"rtt": percentiles(rtts), "cost": percentiles(costs)}


def sustained(link: Path, seconds: float) -> list[dict]:
    rows = []
    with EmulatorProcess(link, rate_hz=1000) as emu:
        for rate in EMULATOR_RATES_HZ:
            if rate < 500:
                continue
            emu.command("reset")
            rig = SerialRig(emu.port, rate_hz=rate)
            loop = ControlLoop(rig, rate_hz=rate)
            try:
                loop.start()
                loop.set_controller("joint_pd", {})
                loop.set_reference({"kind": "step", "amplitude": 0.0})
                loop.run(duration_s=seconds)
                deadline = time.monotonic() + seconds + 10
                while loop.mode is Mode.RUNNING and time.monotonic() < deadline:
                    time.sleep(0.01)
                st = loop.status()
                ls = rig.link_stats
                es = emu.status()
            finally:
                loop.shutdown()
            ok = (
                st["reason"] == "run complete"
                and st["timing"]["overruns"] == 0
                and ls["stale_reads"] == 0
                and ls["lost"] == 0
                and ls["crc_errors"] + ls["framing_errors"] == 0
            )
            rows.append(
                {
                    "rate": rate,
                    "ok": ok,
                    "reason": st["reason"],
                    "overruns": st["timing"]["overruns"],
                    "cycles": st["timing"]["cycles"],
                    "pe_p99_us": st["timing"]["period_error_p99_s"] * 1e6,
                    "exec_p50_us": st["timing"]["exec_time_p50_s"] * 1e6,
                    "exec_p99_us": st["timing"]["exec_time_p99_s"] * 1e6,
                    "stale": ls["stale_reads"],
                    "lost": ls["lost"],
                    "late": ls["late"],
                    "dev_late_ms": es["max_tick_lateness_s"] * 1e3,
                }
            )
            print(rows[-1], flush=True)
    return rows


def _rate_table(rows: list[dict]) -> list[str]:
    lines = [
        "| rate [Hz] | sustained | overruns | stale reads | lost | late | loop period error "
        "p99 [µs] | cycle exec p50 / p99 [µs] | board tick lateness max [ms] | end |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['rate']} | {'yes' if r['ok'] else 'no'} | {r['overruns']} | {r['stale']} | "
            f"{r['lost']} | {r['late']} | {r['pe_p99_us']:.0f} | "
            f"{r['exec_p50_us']:.0f} / {r['exec_p99_us']:.0f} | "
            f"{r['dev_late_ms']:.1f} | {r['reason']} |"
        )
    best = max((r["rate"] for r in rows if r["ok"]), default=None)
    lines += [
        "",
        f"Highest sustained rate: **{best} Hz**." if best else "Highest sustained rate: **none**.",
        "",
    ]
    return lines


def report(rt_lock: dict, rt_stream: dict, runs: dict[str, list[dict]], seconds: float) -> str:
    load = os.getloadavg()
    lines = [
        SECTION,
        "",
        f"`bench/bench_serial.py`: SerialRig ↔ pty ↔ emulator process (`hw.emulator`, device "
        f"thread SCHED_FIFO), Python {platform.python_version()}, {os.cpu_count()} CPUs, "
        f"{time.strftime('%Y-%m-%d')}; load average at the end of the run "
        f"{load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f} (the benchmark's own processes "
        "make about 1.5; more means other work shared the VM and owns part of the p99s).",
        "",
        "| round trip, COMMAND → echoing SAMPLE | p50 [µs] | p99 [µs] | max [µs] |",
        "|---|---|---|---|",
        "| lockstep board (pure link: driver + pty + emulator) | "
        + " | ".join(f"{v:.0f}" for v in rt_lock["rtt"])
        + " |",
        "| streaming board at 1 kHz (link + wait for the next tick) | "
        + " | ".join(f"{v:.0f}" for v in rt_stream["rtt"])
        + " |",
        "| host cost of one cycle, `read()` + `write()` | "
        + " | ".join(f"{v:.0f}" for v in rt_lock["cost"])
        + " |",
        "",
        f"Sustained rate: ControlLoop (real time, joint PD holding 0) over the serial path, "
        f"{seconds:g} s per rate; sustained = run complete with no overrun, no stale reading "
        "and no lost or corrupted frame (one stale reading FAULTs the loop, by design).",
        "",
    ]
    for mode, rows in runs.items():
        lines += [f"Loop thread {mode}:", "", *_rate_table(rows)]
    return "\n".join(lines)


def write_section(text: str) -> None:
    old = RESULTS.read_text() if RESULTS.exists() else "# Benchmark results\n"
    if SECTION in old:
        head, _, rest = old.partition(SECTION)
        nxt = rest.find("\n## ")
        tail = rest[nxt + 1 :] if nxt >= 0 else ""
        new = head + text + ("\n" + tail if tail else "")
    else:
        new = old.rstrip("\n") + "\n\n" + text
    RESULTS.write_text(new)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=2.0, help="run time per rate [s]")
    ap.add_argument("--round-trips", type=int, default=2000)
    ap.add_argument("--write-results", action="store_true")
    ap.add_argument(
        "--no-fifo", action="store_true", help="skip the SCHED_FIFO run of the loop thread"
    )
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        link = Path(tmp) / "flexlink-bench"
        rt_lock = round_trips(link, "lockstep", 1000, args.round_trips)
        print("lockstep", rt_lock, flush=True)
        rt_stream = round_trips(link, "realtime", 1000, args.round_trips)
        print("streaming", rt_stream, flush=True)
        runs = {"at normal priority": sustained(link, args.seconds)}
        if not args.no_fifo and hasattr(os, "sched_setscheduler"):
            try:  # threads inherit the policy: the loop thread started next runs FIFO
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(5))
            except OSError:
                pass
            else:
                try:
                    runs["SCHED_FIFO (priority 5, below the board's 10)"] = sustained(
                        link, args.seconds
                    )
                finally:
                    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    text = report(rt_lock, rt_stream, runs, args.seconds)
    print(text)
    if args.write_results:
        write_section(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
