"""The lab server under load (issue 5): does serving many viewers disturb the 1 kHz loop?

One real server (subprocess, default settings: loop in its own process on its own CPU, sim
rig, viser scene on) runs a recorded run per phase — the open-loop law at zero torque, so only
timing can end it early — while this script loads it:

- idle: nothing connected (the reference figure, same server process, same run settings);
- 1, 10, 50 websocket stream clients (full rate, no decimation) in separate client processes,
  plus REST calls at 20/s (GET state / controller / runs, PATCH gains: live tuning).

Per phase it reports, from the run's own recorded samples (every cycle): the loop's period
error p50 / p99 / max and overrun count (cycles missed); from the clients: sample-to-client
latency p50 / p99 (arrival time minus the sample's time on the server's monotonic clock),
frames/s per client and frames lost; REST latency; and CPU of the server process and of the
loop process over the phase.

Run:  .venv/bin/python bench/bench_server.py [--seconds 10] [--write]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

LECTURER = "bench-lecturer-token"
T_ROW = re.compile(r"\[([-+0-9.eE]+),")
CLIENTS_PER_PROCESS = 25
TICKS = os.sysconf("SC_CLK_TCK")


# --- the server ---------------------------------------------------------------------------
def start_server(data_dir: Path, stream_hz: float) -> tuple[subprocess.Popen[bytes], str, int]:
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen(1024)
    port = sock.getsockname()[1]
    env = {
        **os.environ,
        "FLEXLAB_DATA_DIR": str(data_dir),
        "FLEXLAB_VISER_PORT": "0",
        "FLEXLAB_LECTURER_TOKEN": LECTURER,
        "FLEXLAB_LOG_LEVEL": "warning",
        "FLEXLAB_LEASE_TTL_S": "600",
        "FLEXLAB_STREAM_HZ": str(stream_hz),
        "PYTHONPATH": str(ROOT),
    }
    log = open(data_dir / "server.log", "ab")  # noqa: SIM115 - as long as the process
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "devkit/serve_fd.py"), str(sock.fileno())],
        pass_fds=(sock.fileno(),),
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    sock.close()
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        try:
            if httpx.get(url + "/api/health", timeout=1).status_code == 200:
                return proc, url, port
        except httpx.TransportError:
            pass
        time.sleep(0.1)
    proc.kill()
    raise RuntimeError("server did not start")


def children(pid: int) -> list[int]:
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(stat[1]) == pid:
            out.append(int(entry.name))
    return out


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICKS  # utime + stime


def loop_pid(server_pid: int) -> int | None:
    """The loop process: the server's child with the highest CPU use."""
    kids = children(server_pid)
    if not kids:
        return None
    return max(kids, key=cpu_seconds)


def clock_offset(url: str, n: int = 40) -> float:
    """Server monotonic time minus loop time of the newest sample, minimised over n reads."""
    best = float("inf")
    with httpx.Client(base_url=url) as c:
        for _ in range(n):
            clock = c.get("/api/state").json()["clock"]
            best = min(best, clock["monotonic_s"] - clock["sample_t"])
            time.sleep(0.01)
    return best


# --- load generators (separate processes) -------------------------------------------------
def stream_clients(ws_url: str, n: int, start: Any, seconds: float, offset: float,
                   out: mp.Queue, ready: Any) -> None:  # fmt: skip
    """n websocket clients in one asyncio process; they measure from ``start.value`` (a
    monotonic time set by the parent once everyone is connected) for ``seconds``."""
    import websockets

    async def one(k: int) -> dict[str, Any]:
        lat: list[float] = []
        frames = lost = 0
        last_seq = None
        async with websockets.connect(ws_url, max_size=None, compression=None) as ws:
            ready.release()
            while start.value == 0.0 or time.monotonic() < start.value:
                await ws.recv()
            t_end = start.value + seconds
            while time.monotonic() < t_end:
                text = await ws.recv()
                now = time.monotonic()
                # Cheap parsing, so the clients (all on this machine) keep up: the frame
                # starts with '{"seq": N,' and each sample row starts with its time t.
                seq = int(text[8 : text.index(",")])
                if last_seq is not None and seq != last_seq + 1:
                    lost += seq - last_seq - 1
                last_seq = seq
                frames += 1
                if k % 5 == 0:  # latencies from every 5th client
                    t = np.array(T_ROW.findall(text, text.index('"samples"')), dtype=float)
                    lat.extend((now - (t + offset)).tolist())
        return {"frames": frames, "lost": lost, "lat": lat}

    async def main() -> None:
        out.put(await asyncio.gather(*(one(k) for k in range(n))))

    asyncio.run(main())


def rest_load(url: str, token: str, seconds: float, rate: float, out: mp.Queue) -> None:
    """REST calls at ``rate`` per second, a realistic mix; reports the latencies."""
    calls = [
        ("GET", "/api/state", None),
        ("GET", "/api/controller", None),
        ("PATCH", "/api/controller/gains", {"gains": {"amplitude": 0.0}}),  # open_loop at 0 N m
        ("GET", "/api/runs", None),
    ]
    lat: list[float] = []
    errors = 0
    with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {token}"}) as c:
        t0 = time.monotonic()
        k = 0
        while True:
            due = t0 + k / rate
            now = time.monotonic()
            if now - t0 > seconds:
                break
            if due > now:
                time.sleep(due - now)
            method, path, body = calls[k % len(calls)]
            start = time.monotonic()
            r = c.request(method, path, json=body)
            lat.append(time.monotonic() - start)
            errors += r.status_code >= 400
            k += 1
    out.put({"lat": lat, "errors": errors})


def state_probe(url: str, until: threading.Event, lat: list[float], rate_hz: float) -> None:
    """GET /api/state at ``rate_hz`` on absolute deadlines until ``until``; each latency [s]
    appended to ``lat`` (the class and audience benches' state p50/p99)."""
    with httpx.Client(base_url=url) as c:
        k, t0 = 0, time.monotonic()
        while not until.is_set():
            t = time.monotonic()
            c.get("/api/state").raise_for_status()
            lat.append(time.monotonic() - t)
            k += 1
            until.wait(max(0.0, t0 + k / rate_hz - time.monotonic()))


def pct(values: list[float], q: float) -> float:
    """The q-th percentile, nan for no values."""
    return float(np.percentile(values, q)) if values else float("nan")


def until_complete(measure: Any, attempts: int = 3) -> dict[str, Any]:
    """``measure()`` again while its run ended early (a starved host), up to ``attempts``
    times; the row says how many it took."""
    for attempt in range(1, attempts + 1):
        r = measure()
        r["attempts"] = attempt
        print(json.dumps(r), flush=True)
        if r["end_reason"] == "run complete":
            break
    return r


# --- one phase ----------------------------------------------------------------------------
def phase(
    url: str, port: int, server_pid: int, token: str, n_clients: int, seconds: float
) -> dict[str, Any]:
    auth = {"Authorization": f"Bearer {token}"}
    ctx = mp.get_context("spawn")
    out: mp.Queue = ctx.Queue()
    ready = ctx.Semaphore(0)
    offset = clock_offset(url)
    start = ctx.Value("d", 0.0)
    procs = []
    for first in range(0, n_clients, CLIENTS_PER_PROCESS):
        n = min(CLIENTS_PER_PROCESS, n_clients - first)
        p = ctx.Process(
            target=stream_clients,
            args=(f"ws://127.0.0.1:{port}/api/stream", n, start, seconds, offset, out, ready),
        )
        p.start()
        procs.append(p)
    for _ in range(n_clients):
        if not ready.acquire(timeout=60):
            raise RuntimeError("stream clients did not connect")
    rest = None
    if n_clients:
        rest = ctx.Process(target=rest_load, args=(url, token, seconds, 20.0, out))
        rest.start()
    time.sleep(1.0)  # let the connections and the REST client settle
    lp = loop_pid(server_pid)
    cpu0 = (cpu_seconds(server_pid), cpu_seconds(lp) if lp else 0.0, time.monotonic())
    httpx.post(url + "/api/reset", headers=auth)  # a previous phase may have faulted
    httpx.put(url + "/api/model", json={}, headers=auth, timeout=30)  # the sim rig at rest
    start.value = time.monotonic()
    r = httpx.post(url + "/api/run", json={"duration_s": seconds}, headers=auth)
    if r.status_code != 200:
        raise RuntimeError(f"run refused: {r.text}")
    run_id = r.json()["run_id"]
    time.sleep(seconds)  # the measuring window
    cpu1 = (cpu_seconds(server_pid), cpu_seconds(lp) if lp else 0.0, time.monotonic())
    results = []
    for _ in range(len(procs) + (rest is not None)):
        results.append(out.get(timeout=120))
    for p in procs + ([rest] if rest else []):
        p.join(30)
    while httpx.get(f"{url}/api/runs/{run_id}").json()["status"] in ("recording", "finishing"):
        time.sleep(0.1)
    meta = httpx.get(f"{url}/api/runs/{run_id}").json()
    text = httpx.get(f"{url}/api/runs/{run_id}/data.csv").text
    header, _, body = text.partition("\n")
    names = [cell.split(" [", 1)[0] for cell in header.split(",")]  # "name [unit]"
    data = np.loadtxt(body.splitlines(), delimiter=",", ndmin=2)
    running = data[:, names.index("mode")] == 1
    if running.sum() < 2:
        running[:] = True  # faulted at once: report the rows there are
    pe = np.abs(data[running, names.index("period_error")])
    ex = data[running, names.index("exec_time")]
    clients = [c for res in results if isinstance(res, list) for c in res]
    rest_res = next((res for res in results if isinstance(res, dict)), None)
    lat = np.array([v for c in clients for v in c["lat"]])
    wall = cpu1[2] - cpu0[2]
    return {
        "clients": n_clients,
        "cycles": int(running.sum()),
        "expected": int(round(seconds * 1000)),
        "end_reason": meta.get("end_reason"),
        "pe_p50": float(np.percentile(pe, 50)),
        "pe_p99": float(np.percentile(pe, 99)),
        "pe_max": float(pe.max()),
        "exec_p99": float(np.percentile(ex, 99)),
        "lat_p50": float(np.percentile(lat, 50)) if lat.size else float("nan"),
        "lat_p99": float(np.percentile(lat, 99)) if lat.size else float("nan"),
        "fps_mean": float(np.mean([c["frames"] for c in clients]) / seconds) if clients else 0,
        "fps_min": float(np.min([c["frames"] for c in clients]) / seconds) if clients else 0,
        "lost": int(sum(c["lost"] for c in clients)),
        "rest_p50": float(np.percentile(rest_res["lat"], 50)) if rest_res else float("nan"),
        "rest_p99": float(np.percentile(rest_res["lat"], 99)) if rest_res else float("nan"),
        "rest_errors": rest_res["errors"] if rest_res else 0,
        "cpu_server": (cpu1[0] - cpu0[0]) / wall,
        "cpu_loop": (cpu1[1] - cpu0[1]) / wall,
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--clients", type=int, nargs="*", default=[0, 1, 10, 50])
    ap.add_argument("--stream-hz", type=float, default=50.0)
    ap.add_argument("--write", action="store_true")
    args = ap.parse_args()
    load_start = os.getloadavg()[0]
    data_dir = Path(tempfile.mkdtemp(prefix="bench-server-"))
    proc, url, port = start_server(data_dir, args.stream_hz)
    rows = []
    try:
        token = httpx.post(url + "/api/lease", json={"name": "bench"}).json()["token"]
        auth = {"Authorization": f"Bearer {token}"}
        # The open-loop law at zero torque: the loop does all its work (read, estimate,
        # control, supervise, write, record) but a starved host cannot destabilise the arm
        # and end the run early; the timing, not the control, is what is measured here.
        hold = {"name": "open_loop", "gains": {"profile": "constant", "amplitude": 0.0}}
        httpx.put(url + "/api/controller", json=hold, headers=auth)
        httpx.put(url + "/api/reference", json={"kind": "step", "amplitude": 0.0}, headers=auth)
        time.sleep(3.0)  # warm-up: the loop and viser settle after start
        for n in args.clients:
            # A run the supervisor cut short (overruns on a starved host) is run again, up to
            # three times; the table says how many attempts each row took.
            rows.append(
                until_complete(lambda n=n: phase(url, port, proc.pid, token, n, args.seconds))
            )
    finally:
        proc.send_signal(2)
        proc.wait(30)
        shutil.rmtree(data_dir, ignore_errors=True)
    base = rows[0] if rows and rows[0]["clients"] == 0 else None
    lines = [
        "| stream clients (+ REST 20/s) | loop period error p50 / p99 / max [ms] | p99 vs idle "
        "| cycles run / due | latency p50 / p99 [ms] | frames/s per client (min) "
        "| frames lost | REST p50 / p99 [ms] (errors) | CPU server / loop [%] "
        "| run ended (attempts) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        label = "idle (none, no REST)" if r["clients"] == 0 else str(r["clients"])
        ratio = f"{r['pe_p99'] / base['pe_p99']:.2f}" if base else "-"
        lat = f"{r['lat_p50'] * 1e3:.1f} / {r['lat_p99'] * 1e3:.1f}" if r["clients"] else "-"
        fps = f"{r['fps_mean']:.1f} ({r['fps_min']:.1f})" if r["clients"] else "-"
        rest = (
            f"{r['rest_p50'] * 1e3:.1f} / {r['rest_p99'] * 1e3:.1f} ({r['rest_errors']})"
            if r["clients"]
            else "-"
        )
        lines.append(
            f"| {label} | {r['pe_p50'] * 1e3:.3f} / {r['pe_p99'] * 1e3:.3f} / "
            f"{r['pe_max'] * 1e3:.2f} | {ratio} | {r['cycles']} / {r['expected']} | {lat} | "
            f"{fps} | {r['lost'] if r['clients'] else '-'} | {rest} | "
            f"{r['cpu_server'] * 100:.0f} / {r['cpu_loop'] * 100:.0f} | "
            f"{r['end_reason']} ({r['attempts']}) |"
        )
    load = os.getloadavg()
    header = (
        "One server process (loop in its own process pinned to the last CPU, sim rig, viser "
        f"scene on, stream at {args.stream_hz:g} frames/s), the open-loop law at zero torque, "
        f"{args.seconds:.0f} s recorded run per row; clients and REST load in separate "
        "processes on the same 2-core machine, placed by the OS ("
        f"load average {load_start:.1f} at the start, "
        f"{load[0]:.1f} at the end), {time.strftime('%Y-%m-%d')}. Period error = cycle start "
        "− its deadline, from every cycle of the run's CSV; latency = arrival at the client − "
        "the sample's time (both on the host's monotonic clock), every sample of every 5th "
        "client. Goal (issue 5): loop p99 ≤ 0.5 ms with 50 clients, latency p99 < 30 ms."
    )
    note = (
        'A run the supervisor ends early ("100 loop overruns within 1 s": the host did not '
        "schedule the loop) is repeated up to three times; its row then shows the last attempt. "
        "Compare the loaded rows with the idle row of the same table: the idle figure is this "
        "host's floor at that moment."
    )
    text = header + "\n\n" + "\n".join(lines) + "\n\n" + note
    print(text)
    if args.write:
        from bench_simulate import write_section

        write_section("Server", text)


if __name__ == "__main__":
    main()
