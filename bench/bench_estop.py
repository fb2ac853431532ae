"""E-STOP press → torque 0, through the rig core's own listener, while the web tier is loaded.

One real server (subprocess, shipped settings and limits: loop in its own process on its own
CPU, E-STOP listener in its own process). Each phase presses E-STOP ``--presses`` times on the
listener (``GET /api/health`` → ``estop.http``) and takes, per press, the time from just before
the request was sent (this process's monotonic clock) to the moment the loop published the
row that applied it — ESTOP, torque 0 — which the loop itself stamps into the shared latch
(``applied_at_s``, the same machine-wide monotonic clock). Phases:

- idle: nothing else; each press from RUNNING (Reset, Run, torque on, press) — the quiet
  baseline; the loaded phases press a latched ESTOP (the same path: the latch is read at the
  top of every cycle whatever the mode) because Reset/Run go through the loaded web tier;
- burst: 200 concurrent ``POST /api/queue`` joins, repeated while pressing;
- db_lock: another process holds ``BEGIN IMMEDIATE`` on ``data_dir/lab.db`` for 30 s, a join
  waits on it, presses spread over the lock;
- pollers: 60 threads polling ``GET /api/state``;
- sigstop: the web process SIGSTOPped for 5 s, presses during the freeze;
- streams: 200 websocket clients on ``/api/stream`` reading every frame;
- idle_again: the baseline repeated at the end (drift of the machine during the run).

Per phase also: ``GET /api/health`` latency (goal < 50 ms), ``GET`` on the listener (the rig
core's own health, which no web load reaches), and a few presses of ``POST /api/estop`` (the
API path, for contrast; 3 s timeout).

Run:  .venv/bin/python bench/bench_estop.py [--presses 50] [--write]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from devkit.live_server import LECTURER_TOKEN, LiveServer, start_server  # noqa: E402

AUTH = {"Authorization": f"Bearer {LECTURER_TOKEN}"}
GOAL_P99_S = 0.020
API_PRESSES = 5


# --- presses --------------------------------------------------------------------------------
def press(url: str) -> tuple[float, float]:
    """One press on the listener, as a browser's bare POST: ([s] from this process starting
    to connect to the loop's torque-0 row, [s] from the listener's receipt to that row);
    inf when it was not applied (the loop was killed instead)."""
    u = urlsplit(url)
    request = (
        f"POST {u.path} HTTP/1.1\r\nHost: {u.netloc}\r\nContent-Length: 0\r\n\r\n"
    ).encode()
    with presser_priority():
        t0 = time.monotonic()
        with socket.create_connection((u.hostname, u.port), timeout=3.0) as sock:
            sock.sendall(request)
            data = b""
            while chunk := sock.recv(4096):
                data += chunk
    body = json.loads(data.split(b"\r\n\r\n", 1)[1])
    if not body.get("applied"):
        return float("inf"), float("inf")
    return body["applied_at_s"] - t0, body["applied_at_s"] - body["received_at_s"]


@contextmanager
def presser_priority() -> Iterator[None]:
    """This thread at SCHED_FIFO 3 for one press where allowed (below the listener's 5 and the
    loop's 10): on a loaded machine a normal-priority presser waits its turn for the CPU,
    which is the client's delay, not the rig's (the browser's own scheduling is not what is
    measured). Only around the press: threads started later must not inherit it."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(3))
        raised = True
    except (OSError, AttributeError):
        raised = False
    try:
        yield
    finally:
        if raised:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def api_press(base: str) -> float:
    """One press of POST /api/estop: [s] until it answered (inf: not within 3 s)."""
    t0 = time.monotonic()
    try:
        httpx.post(base + "/api/estop", timeout=3.0)
    except httpx.HTTPError:
        return float("inf")
    return time.monotonic() - t0


def health_latency(base: str, path: str = "/api/health") -> float:
    """One ``GET`` of ``path`` on a fresh connection, the client raised like the presser:
    [s] until the whole answer arrived (inf: not within 3 s)."""
    u = urlsplit(base)
    request = f"GET {path} HTTP/1.1\r\nHost: {u.netloc}\r\nConnection: close\r\n\r\n"
    with presser_priority():
        t0 = time.monotonic()
        try:
            with socket.create_connection((u.hostname, u.port), timeout=3.0) as sock:
                sock.sendall(request.encode())
                while sock.recv(65536):
                    pass
        except OSError:
            return float("inf")
        return time.monotonic() - t0


def summary(values: list[Any], col: int | None = None) -> dict[str, float]:
    """p50/p99/max [s] (``col``: that element of each press's tuple)."""
    a = np.asarray([v[col] for v in values] if col is not None else values, dtype=float)
    if a.size == 0:
        return {"n": 0, "p50": math.nan, "p99": math.nan, "max": math.nan, "lost": 0}
    return {
        "n": int(a.size),
        "p50": float(np.percentile(a, 50)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
        "lost": int(np.sum(~np.isfinite(a))),
    }


def presses_spread(url: str, base: str, n: int, over_s: float) -> dict[str, Any]:
    """``n`` presses spread over ``over_s`` [s], health probed between them, then API presses."""
    gap = over_s / n
    lat, health, rig = [], [], []
    for k in range(n):
        lat.append(press(url))
        if k % 3 == 0:
            health.append(health_latency(base))
            rig.append(health_latency(url, urlsplit(url).path))
        time.sleep(gap)  # spacing the presses over the load, not synchronisation
    api = [api_press(base) for _ in range(API_PRESSES)]
    return {"estop": lat, "health": health, "rig": rig, "api": api}


# --- loads ----------------------------------------------------------------------------------
@contextmanager
def background(work: Callable[[threading.Event], None], threads: int = 1) -> Iterator[None]:
    stop = threading.Event()
    pool = [threading.Thread(target=work, args=(stop,), daemon=True) for _ in range(threads)]
    for t in pool:
        t.start()
    try:
        yield
    finally:
        stop.set()
        for t in pool:
            t.join(30)


def join_burst(base: str, n: int, tag: str) -> None:
    async def main() -> None:
        limits = httpx.Limits(max_connections=n)
        async with httpx.AsyncClient(base_url=base, timeout=60.0, limits=limits) as client:
            await asyncio.gather(
                *(client.post("/api/queue", json={"name": f"s{tag}x{i}"}) for i in range(n)),
                return_exceptions=True,
            )

    asyncio.run(main())


def bursts(base: str) -> Callable[[threading.Event], None]:
    def work(stop: threading.Event) -> None:
        k = 0
        while not stop.is_set():
            join_burst(base, 200, f"{k}")
            k += 1

    return work


def pollers(base: str) -> Callable[[threading.Event], None]:
    def work(stop: threading.Event) -> None:
        with httpx.Client(base_url=base, timeout=30.0) as client:
            while not stop.is_set():
                try:
                    client.get("/api/state")
                except httpx.HTTPError:
                    pass

    return work


def streams(ws_url: str, n: int, ready: threading.Event) -> Callable[[threading.Event], None]:
    from websockets.asyncio.client import connect

    def work(stop: threading.Event) -> None:
        async def one() -> None:
            try:
                async with connect(ws_url, max_size=None, open_timeout=30) as ws:
                    while not stop.is_set():
                        try:
                            await asyncio.wait_for(ws.recv(), 0.5)
                        except TimeoutError:
                            pass
            except Exception:  # noqa: BLE001 - a refused client is load too
                pass

        async def main() -> None:
            tasks = [asyncio.create_task(one()) for _ in range(n)]
            await asyncio.sleep(3.0)  # let the handshakes complete before pressing
            ready.set()
            await asyncio.gather(*tasks)

        asyncio.run(main())

    return work


LOCK_SCRIPT = """
import sqlite3, sys, time
db = sqlite3.connect(sys.argv[1], timeout=30, isolation_level=None)
db.execute("BEGIN IMMEDIATE")
print("locked", flush=True)
time.sleep(float(sys.argv[2]))
db.execute("ROLLBACK")
"""


# --- phases ---------------------------------------------------------------------------------
def idle_from_running(op: httpx.Client, url: str, base: str, n: int) -> dict[str, Any]:
    """``n`` presses, each from RUNNING with torque on. A run that ends by itself first (a
    stall FAULT on a loaded machine) is counted and retried, at most ``3 n`` runs in all."""
    lat, health, rig, ended = [], [], [], []
    op.put("/api/reference", json={"kind": "step", "amplitude": 0.3})
    for _ in range(3 * n):
        if len(lat) == n:
            break
        op.post("/api/reset")
        r = op.post("/api/run", json={"duration_s": 30, "home": False})
        if r.status_code != 200:
            raise RuntimeError(f"run refused: {r.text}")
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:  # polled: torque appears within a few cycles
            s = op.get("/api/state").json()
            if s["mode"] != "RUNNING" or abs(s["sample"]["torque"] or 0.0) > 1e-3:
                break
            time.sleep(0.005)
        if s["mode"] != "RUNNING":
            ended.append(s["reason"])
            continue
        lat.append(press(url))
        health.append(health_latency(base))
        rig.append(health_latency(url, urlsplit(url).path))
    from_running = len(lat)
    if ended:
        print(f"  {len(ended)} runs ended by themselves before the press: {ended[0]}", flush=True)
    if from_running < n:  # the loaded machine faults every run: press the latch instead
        op.post("/api/estop")
        rest = presses_spread(url, base, n - from_running, 0.02 * (n - from_running))
        lat += rest["estop"]
        health += rest["health"]
        rig += rest["rig"]
    api = [api_press(base) for _ in range(API_PRESSES)]
    return {"estop": lat, "health": health, "rig": rig, "api": api, "from_running": from_running}


def run_phases(server: LiveServer, n: int) -> dict[str, dict[str, Any]]:
    base = server.url
    out: dict[str, dict[str, Any]] = {}
    with httpx.Client(base_url=base, timeout=30.0, headers=AUTH) as op:
        url = op.get("/api/health").json()["estop"]["http"]
        print(f"listener {url}", flush=True)
        out["idle"] = idle_from_running(op, url, base, n)
        report_phase("idle", out["idle"])
        op.post("/api/estop")  # latched from here on

        with background(bursts(base)):
            time.sleep(0.4)  # the first burst is in flight (the issue pressed 0.4 s after)
            out["burst"] = presses_spread(url, base, n, 3.0)
        report_phase("burst", out["burst"])

        lock_s = 30.0
        db = server.data_dir / "lab.db"
        holder = subprocess.Popen(
            [sys.executable, "-c", LOCK_SCRIPT, str(db), str(lock_s)],
            stdout=subprocess.PIPE,
            text=True,
        )
        try:
            assert holder.stdout is not None and holder.stdout.readline().strip() == "locked"
            # A join that now waits on the lock (the web tier's side of the load).
            blocked = threading.Thread(target=join_burst, args=(base, 20, "lock"), daemon=True)
            blocked.start()
            out["db_lock"] = presses_spread(url, base, n, lock_s - 6.0)
        finally:
            holder.wait(lock_s + 10)
        report_phase("db_lock", out["db_lock"])

        with background(pollers(base), threads=60):
            time.sleep(1.0)
            out["pollers"] = presses_spread(url, base, n, 3.0)
        report_phase("pollers", out["pollers"])

        pid = server.proc.pid
        os.kill(pid, signal.SIGSTOP)
        try:
            lat, rig = [], []
            t_end = time.monotonic() + 4.5
            for k in range(n):
                lat.append(press(url))
                if k % 3 == 0:
                    rig.append(health_latency(url, urlsplit(url).path))
                time.sleep(max(0.0, (t_end - time.monotonic()) / (n - len(lat) + 1)))
        finally:
            time.sleep(max(0.0, t_end + 0.5 - time.monotonic()))  # the 5 s freeze
            os.kill(pid, signal.SIGCONT)
        out["sigstop"] = {"estop": lat, "health": [], "rig": rig, "api": []}
        report_phase("sigstop", out["sigstop"])

        ready = threading.Event()
        with background(streams(server.ws_url, 200, ready)):
            ready.wait(60)
            out["streams"] = presses_spread(url, base, n, 3.0)
        report_phase("streams", out["streams"])

        op.post("/api/reset")
        out["idle_again"] = idle_from_running(op, url, base, n)
        report_phase("idle_again", out["idle_again"])
        op.post("/api/stop")
    return out


def ms(x: float) -> str:
    if math.isnan(x):
        return "-"
    return "lost" if not np.isfinite(x) else f"{1e3 * x:.2f}"


def report_phase(name: str, phase: dict[str, Any]) -> None:
    e = summary(phase["estop"], 0)
    i = summary(phase["estop"], 1)
    line = (
        f"{name:11s} estop p50 {ms(e['p50'])} p99 {ms(e['p99'])} max {ms(e['max'])} ms "
        f"(listener→row p99 {ms(i['p99'])})"
    )
    if phase["health"]:
        h = summary(phase["health"])
        line += f" | health p99 {ms(h['p99'])} max {ms(h['max'])} ms"
    if phase["api"]:
        a = summary(phase["api"])
        line += f" | /api/estop p50 {ms(a['p50'])} max {ms(a['max'])} ms"
    print(line, flush=True)


def table(out: dict[str, dict[str, Any]]) -> str:
    base = summary(out["idle"]["estop"], 0)["p99"]
    rows = [
        "| phase | presses | E-STOP p50 [ms] | p99 [ms] | max [ms] | p99 / idle p99 | "
        "listener→row p99 / max [ms] | `/api/health` p99 / max [ms] | "
        "rig health p99 / max [ms] | `/api/estop` p50 / max [ms] |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, phase in out.items():
        e = summary(phase["estop"], 0)
        i = summary(phase["estop"], 1)
        h = summary(phase["health"]) if phase["health"] else None
        g = summary(phase["rig"])
        a = summary(phase["api"]) if phase["api"] else None
        note = f" ({phase['from_running']} from RUNNING)" if "from_running" in phase else ""
        rows.append(
            f"| {name} | {e['n']}{note} | {ms(e['p50'])} | {ms(e['p99'])} | {ms(e['max'])} | "
            f"{e['p99'] / base:.2f} | {ms(i['p99'])} / {ms(i['max'])} | "
            + (f"{ms(h['p99'])} / {ms(h['max'])}" if h else "(web frozen)")
            + f" | {ms(g['p99'])} / {ms(g['max'])} | "
            + (f"{ms(a['p50'])} / {ms(a['max'])}" if a else "(web frozen)")
            + " |"
        )
    return "\n".join(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presses", type=int, default=50)
    ap.add_argument("--write", action="store_true", help="append the table to bench/RESULTS.md")
    args = ap.parse_args()
    # (start_server keeps this process, its load threads and clients, off the loop's CPU)
    data = Path(tempfile.mkdtemp(prefix="bench-estop-"))
    server = start_server(
        data,
        viser="false",
        queue_max="100000",  # every join of the burst reaches the queue (not a 429)
        join_burst="100000",
        join_rate_per_s="1000",
        stream_max_clients="400",
    )
    t0 = time.monotonic()
    health = httpx.get(server.url + "/api/health", timeout=10).json()
    isolation = (
        f"loop pinned to CPU {health['loop_cpu']}"
        if health.get("loop_cpu") is not None
        else f"loop NOT pinned ({health.get('loop_cpu_note', '')})"
    )
    print(isolation, flush=True)
    try:
        out = run_phases(server, args.presses)
    finally:
        server.stop()
    load = os.getloadavg()
    text = table(out)
    worst = max(summary(p["estop"], 0)["p99"] for p in out.values() if p["estop"])
    verdict = "met" if worst < GOAL_P99_S else "NOT met"
    print(text)
    print(
        f"goal p99 < {1e3 * GOAL_P99_S:.0f} ms in every phase: {verdict} (worst {ms(worst)} ms); "
        f"{time.monotonic() - t0:.0f} s; load average {load[0]:.1f}"
    )
    if args.write:
        with open(ROOT / "bench" / "RESULTS.md", "a", encoding="utf-8") as f:
            f.write(
                f"\n\n### E-STOP through the rig core's listener under web-tier load "
                f"(bench_estop.py, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())})\n\n"
                f"Load average at the end {load[0]:.1f} (other work shared the machine); "
                f"{isolation}. Press: a bare HTTP POST on a new connection, the presser at "
                "SCHED_FIFO 3 during it; time from connecting to the loop's own stamp of its "
                "ESTOP torque-0 row; listener→row: from the listener's receipt. Loaded phases "
                "press a latched ESTOP (Reset/Run would go through the loaded web tier).\n"
                "`/api/health`, rig health (`GET` on the listener: the rig core's own health) "
                "and `/api/estop`: a fresh connection each, same priority.\n"
                f"Goal p99 < 20 ms in every phase: **{verdict}** (worst p99 {ms(worst)} ms).\n\n"
                f"{text}\n"
            )


if __name__ == "__main__":
    main()
