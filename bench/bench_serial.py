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
3. ``--steps N``: the README's emulator workflow N times: ``flexlab emulator --rate 1000`` in
   its own process, a real server on ``--backend serial`` (uvicorn, loop process, shipped
   limits), strain feedback, ``POST /api/run`` of a 1 rad step (homing first, the default);
   how many end "run complete", and each run's cycles without a fresh reading (ridden through)
   and the link's lost / late frames. ``--loop-process`` runs the same steps on the loop
   process alone (``LoopProcess`` on the serial backend, what the server runs), and
   ``--timing-limits-off`` there switches off the stall and overrun limits (every other limit,
   the 20 ms staleness bound included, as shipped): a diagnostic that separates staleness
   from a loaded machine's loop stalls.

    .venv/bin/python bench/bench_serial.py [--seconds 2] [--write-results]
    .venv/bin/python bench/bench_serial.py --steps 20 [--step-seconds 3] [--write-results]

With ``--write-results`` the figures replace the "## Serial path" section of bench/RESULTS.md
(``--steps``: the "## Serial workflow" section).
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import platform
import re
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from controlcore.loop import ControlLoop  # noqa: E402
from controlcore.loop_process import LoopProcess  # noqa: E402
from controlcore.safety import Mode, SafetyLimits  # noqa: E402
from devkit.emulator import EmulatorProcess  # noqa: E402
from devkit.live_server import start_server, wait_run_closed  # noqa: E402
from hw import make_backend  # noqa: E402
from hw.emulator import EMULATOR_RATES_HZ  # noqa: E402
from hw.serial_rig import SerialRig  # noqa: E402

RESULTS = ROOT / "bench" / "RESULTS.md"
SECTION = "## Serial path"
WORKFLOW_SECTION = "## Serial workflow"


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
        "and no lost or corrupted frame (a stale reading, no fresh sample for 20 ms, FAULTs the "
        "loop; shorter gaps are ridden through).",
        "",
    ]
    for mode, rows in runs.items():
        lines += [f"Loop thread {mode}:", "", *_rate_table(rows)]
    return "\n".join(lines)


def workflow_steps(link: Path, data_dir: Path, n: int, seconds: float) -> list[dict]:
    """The README's emulator workflow: ``n`` homed 1 rad strain-feedback steps on a real
    server over the serial backend at 1 kHz; one row per run."""
    rows: list[dict] = []
    with EmulatorProcess(link, rate_hz=1000) as emu:
        server = start_server(
            data_dir,
            backend="serial",
            backend_options=json.dumps({"port": str(emu.link)}),
            rate_hz="1000",
            viser="false",
            lease_ttl_s="3600",
        )
        try:
            with httpx.Client(base_url=server.url, timeout=30.0) as c:
                r = c.post("/api/lease", json={"name": "bench_serial"})
                r.raise_for_status()
                c.headers["Authorization"] = f"Bearer {r.json()['token']}"
                c.put("/api/controller", json={"name": "strain_feedback"}).raise_for_status()
                c.put("/api/reference", json={"kind": "step", "amplitude": 1.0})
                link_before = c.get("/api/state").json()["backend"]["link_stats"]
                for k in range(n):
                    state = c.get("/api/state").json()
                    if state["mode"] in ("FAULT", "ESTOP"):
                        c.post("/api/reset", json={}).raise_for_status()
                    r = c.post("/api/run", json={"duration_s": seconds})
                    if r.status_code != 200:  # homing refused or faulted
                        body = r.json()
                        rows.append({"k": k, "ok": False, "reason": body.get("message")})
                        print(rows[-1], flush=True)
                        continue
                    run_id = r.json()["run_id"]
                    meta = wait_run_closed(c, run_id, timeout=seconds + 60.0)
                    state = c.get("/api/state").json()
                    link = state["backend"]["link_stats"]
                    run = state["run"]
                    rows.append(
                        {
                            "k": k,
                            "ok": meta["end_reason"] == "run complete",
                            "reason": meta["end_reason"],
                            "cycles": round(seconds * 1000),
                            "stale": run.get("stale_cycles", 0),
                            "stale_max_ms": 1e3 * run.get("stale_max_s", 0.0),
                            "lost": link["lost"] - link_before["lost"],
                            "late": link["late"] - link_before["late"],
                            "repeated": link["repeated_reads"] - link_before["repeated_reads"],
                            "age_max_ms": 1e3 * link["age_max_s"],
                            "overruns": meta["loop_timing"]["overruns"],
                            # [s] into the run when it faulted (None: it did not)
                            "fault_at_s": next(
                                (f["t"] - (meta.get("t0_s") or 0.0) for f in meta["faults"]),
                                None,
                            ),
                        }
                    )
                    link_before = link
                    print(rows[-1], flush=True)
        finally:
            server.stop()
    return rows


def process_steps(link: Path, n: int, seconds: float, timing_off: bool) -> list[dict]:
    """The same steps on ``LoopProcess`` over the serial backend (no server)."""
    rows: list[dict] = []
    limits = None
    if timing_off:
        off = 10**9
        limits = SafetyLimits(
            max_stall_s=math.inf, max_consecutive_overruns=off, max_overruns_per_second=off
        )
    with EmulatorProcess(link, rate_hz=1000) as emu:
        loop = LoopProcess(
            functools.partial(make_backend, "serial", port=str(emu.link)),
            rate_hz=1000.0,
            spin_s=3e-4,
            isolate_cpu=True,
            limits=limits,
        )
        try:
            loop.set_controller("strain_feedback", {})
            loop.set_reference({"kind": "step", "amplitude": 1.0})
            link_before = loop.status().backend["link_stats"]
            for k in range(n):
                if loop.status().mode in ("FAULT", "ESTOP"):
                    loop.reset()
                homed = loop.home()
                if homed["mode"] != "IDLE":
                    rows.append({"k": k, "ok": False, "reason": f"homing: {homed['reason']}"})
                    print(rows[-1], flush=True)
                    continue
                loop.run(duration_s=seconds)
                deadline = time.monotonic() + seconds + 30.0
                while loop.status().mode == "RUNNING" and time.monotonic() < deadline:
                    time.sleep(0.05)  # polling interval, bounded by the deadline
                st = loop.status()
                link = st.backend["link_stats"]
                ended = [tr for tr in st.transitions if tr["from"] == "RUNNING"]
                rows.append(
                    {
                        "k": k,
                        "ok": bool(ended) and ended[-1]["reason"] == "run complete",
                        "reason": ended[-1]["reason"] if ended else st.reason,
                        "cycles": round(seconds * 1000),
                        "stale": st.run.get("stale_cycles", 0),
                        "stale_max_ms": 1e3 * st.run.get("stale_max_s", 0.0),
                        "lost": link["lost"] - link_before["lost"],
                        "late": link["late"] - link_before["late"],
                        "repeated": link["repeated_reads"] - link_before["repeated_reads"],
                        "age_max_ms": 1e3 * link["age_max_s"],
                        "overruns": st.timing["overruns"],
                    }
                )
                link_before = link
                print(rows[-1], flush=True)
        finally:
            loop.shutdown()
    return rows


def workflow_report(
    rows: list[dict], seconds: float, how: str = "", timing_off: bool = False
) -> str:
    done = sum(r["ok"] for r in rows)
    ran = [r for r in rows if "stale" in r]
    load = os.getloadavg()
    stale = sum(r["stale"] for r in ran)
    cycles = sum(r["cycles"] for r in ran)
    worst = max((r["stale_max_ms"] for r in ran), default=0.0)
    bound_ms = SafetyLimits().max_stale_s * 1e3
    stall = "stall and overrun limits off, the rest shipped" if timing_off else "shipped limits"
    flags = (" --loop-process" if how else "") + (" --timing-limits-off" if timing_off else "")
    lines = [
        f"{WORKFLOW_SECTION}{how}",
        "",
        f"`bench/bench_serial.py --steps {len(rows)}{flags}`: the README's "
        "emulator workflow (emulator process at 1 kHz, "
        f"{'loop process alone' if how else 'real server on `--backend serial`, loop process'}, "
        f"{stall}), "
        f"strain feedback, {len(rows)} × {'`home()` + `run()`' if how else '`POST /api/run`'} of a "
        f"1 rad step for {seconds:g} s "
        f"(homing first), Python {platform.python_version()}, {os.cpu_count()} CPUs, "
        f"{time.strftime('%Y-%m-%d')}; load average at the end {load[0]:.1f} / {load[1]:.1f} / "
        f"{load[2]:.1f}.",
        "",
        f"**{done} of {len(rows)} runs complete.** Cycles without a fresh reading, ridden "
        f"through: {stale} of {cycles} ({100 * stale / max(cycles, 1):.2f} %); the longest "
        f"spell {worst:.0f} ms (bound {bound_ms:g} ms).",
        "",
        f"Over the runs that ran: {sum(r['lost'] for r in ran)} frames lost, "
        f"{sum(r['late'] for r in ran)} late, {sum(r['repeated'] for r in ran)} repeated reads, "
        f"newest-sample age at most {max((r['age_max_ms'] for r in ran), default=0.0):.1f} ms.",
        "",
    ]
    # The other runs grouped by how they ended (reason up to its long contention note).
    groups: dict[str, list[tuple[int, int]]] = {}
    for r in rows:
        if not r["ok"]:
            reason = str(r["reason"]).split(": likely")[0]
            found = re.search(r"(\d+) ms", reason)
            key = re.sub(r"\d+ ms", "N ms", reason)
            groups.setdefault(key, []).append((r["k"] + 1, int(found[1]) if found else 0))
    if any("loop stalled" in key or "overruns" in key for key in groups):
        lines += [
            'A "loop stalled" or overrun end is the loaded machine\'s (the loop process had '
            "no CPU of its own), not the link's: `--loop-process --timing-limits-off` separates "
            "the two. Before the ride-through (issue 26) every homing and run ended in FAULT "
            '"unusable measurement (status 17)" within a second, on an idle machine too.',
            "",
        ]
    if groups:
        lines += ["| ended | runs | N |", "|---|---|---|"]
        for key, runs in groups.items():
            ms = sorted(v for _, v in runs)
            span = f"{ms[0]}–{ms[-1]}" if "N ms" in key else ""
            lines.append(f"| {key} | {len(runs)}: {', '.join(str(k) for k, _ in runs)} | {span} |")
        lines.append("")
    return "\n".join(lines + [""])


def write_section(text: str, section: str = SECTION) -> None:
    old = RESULTS.read_text() if RESULTS.exists() else "# Benchmark results\n"
    if section + "\n" in old:  # the heading line itself ("## Serial workflow" is a prefix)
        head, _, rest = old.partition(section + "\n")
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
    ap.add_argument("--steps", type=int, default=0, help="run the workflow benchmark instead")
    ap.add_argument("--step-seconds", type=float, default=3.0, help="duration of each step [s]")
    ap.add_argument("--loop-process", action="store_true", help="steps without the server")
    ap.add_argument(
        "--timing-limits-off", action="store_true", help="--loop-process: no stall/overrun FAULT"
    )
    args = ap.parse_args(argv)
    if args.steps:
        with tempfile.TemporaryDirectory() as tmp:
            link = Path(tmp) / "flexlink-L"
            if args.loop_process:
                rows = process_steps(link, args.steps, args.step_seconds, args.timing_limits_off)
            else:
                rows = workflow_steps(link, Path(tmp) / "data", args.steps, args.step_seconds)
        how = " (loop process alone)" if args.loop_process else ""
        if args.timing_limits_off:
            how += ", timing limits off"
        text = workflow_report(rows, args.step_seconds, how, args.timing_limits_off)
        print(text)
        if args.write_results:
            write_section(text, WORKFLOW_SECTION + how)
        return 0 if all(r["ok"] for r in rows) else 1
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
