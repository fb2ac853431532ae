"""How fast does the server notice that its loop process died (issue 13)?

One real server (subprocess, default settings: the loop in its own process on its own CPU)
runs a step; this script connects a stream client, SIGKILLs the loop process and measures:

- noticed: the server's own figure, from the death's reason in ``/api/health`` (the time
  between the loop's newest cycle start and the moment the server counted the loop down);
- close: SIGKILL → the stream client receives the close frame (1011, "control loop down"),
  on the shared monotonic clock;

then ``POST /api/reset`` and again, ``--kills`` times. The baseline is a second server in the
same run with the lifeline switched off (``FLEXLAB_LOOP_LIFELINE=off``), which falls back to
the process's sentinel (ready once the kernel has torn the child down).

Run:  .venv/bin/python bench/bench_loop_death.py [--kills 10]
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import signal
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

from bench_server import LECTURER, children, cpu_seconds, start_server  # noqa: E402

NOTICED = re.compile(r"noticed ([0-9.]+) ms after its last cycle")


def loop_pid(server_pid: int) -> int:
    """The loop process: the child running SCHED_FIFO (where permitted), else the one using
    the most CPU *now* (a fresh loop process after a reset has used less in all)."""
    kids = children(server_pid)
    fifo = [pid for pid in kids if os.sched_getscheduler(pid) == os.SCHED_FIFO]
    if len(fifo) == 1:
        return fifo[0]
    before = {pid: cpu_seconds(pid) for pid in kids}
    time.sleep(0.3)
    return max(kids, key=lambda pid: cpu_seconds(pid) - before[pid])


def kill_once(url: str, port: int, server_pid: int) -> tuple[float, float | None, str]:
    auth = {"Authorization": f"Bearer {LECTURER}"}
    r = httpx.post(url + "/api/reset", headers=auth, timeout=30)
    r.raise_for_status()
    lp = loop_pid(server_pid)
    with connect(f"ws://127.0.0.1:{port}/api/stream", max_size=None) as ws:
        ws.recv(timeout=5)
        r = httpx.post(url + "/api/run", json={"duration_s": 30}, headers=auth, timeout=30)
        r.raise_for_status()
        time.sleep(0.5)  # well into the run: every cycle is recorded and streamed
        t_kill = time.monotonic()
        os.kill(lp, signal.SIGKILL)
        try:
            while True:
                ws.recv(timeout=5)
        except ConnectionClosed:
            t_close = time.monotonic()
    reason = httpx.get(url + "/api/health", timeout=5).json()["reason"]
    m = NOTICED.search(reason)
    return 1e3 * (t_close - t_kill), float(m.group(1)) if m else None, reason


def measure(kills: int, lifeline: bool) -> dict[str, list[float]]:
    if not lifeline:
        os.environ["FLEXLAB_LOOP_LIFELINE"] = "off"
    os.environ["FLEXLAB_SIMULATE_PREWARM"] = "false"  # no simulation worker among the children
    tmp = Path(tempfile.mkdtemp(prefix="flexlab-death-"))
    proc, url, port = start_server(tmp, 50.0)
    out: dict[str, list[float]] = {"close_ms": [], "noticed_ms": []}
    try:
        for _ in range(kills):
            close_ms, noticed_ms, reason = kill_once(url, port, proc.pid)
            out["close_ms"].append(close_ms)
            if noticed_ms is not None:
                out["noticed_ms"].append(noticed_ms)
        out["reason"] = [reason]  # type: ignore[list-item]
    finally:
        os.environ.pop("FLEXLAB_LOOP_LIFELINE", None)
        proc.send_signal(signal.SIGINT)
        proc.wait(30)
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def _fmt(xs: list[float]) -> str:
    if not xs:
        return "-"
    a = np.asarray(xs)
    return f"median {np.median(a):.2f}, min {a.min():.2f}, max {a.max():.2f}"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--kills", type=int, default=10)
    args = ap.parse_args()
    base = measure(args.kills, lifeline=False)
    new = measure(args.kills, lifeline=True)
    print(f"{args.kills} SIGKILLs of the loop process each, during a recorded run")
    for name, res in (("sentinel (baseline)", base), ("lifeline", new)):
        print(f"{name:20s} noticed [ms]: {_fmt(res['noticed_ms'])}")
        print(f"{'':20s} close   [ms]: {_fmt(res['close_ms'])}")
        print(f"{'':20s} reason: {res['reason'][0]}")
    ratio = np.median(new["close_ms"]) / np.median(base["close_ms"])
    print(f"close latency, lifeline / sentinel (medians): {ratio:.2f}")
    if new["noticed_ms"] and base["noticed_ms"]:
        ratio = np.median(new["noticed_ms"]) / np.median(base["noticed_ms"])
        print(f"noticed, lifeline / sentinel (medians): {ratio:.2f}")


if __name__ == "__main__":
    main()
