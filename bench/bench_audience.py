"""An audience on the bus (issue 23): what 0 to 1,000 console viewers on NATS cost the rig.

One real server (subprocess, default settings: the loop in its own process, the embedded
nats-server, the 3D scene on), measured phase by phase in the same run:

- NATS viewers: N raw scripted clients on nats-server's websocket (the console's path: the
  viewer user of ``GET /api/bus``, subscribed to ``samples`` and ``state``), N = 0, 100, 300,
  1000, in client processes at SCHED_IDLE off the loop's CPU, so that the figures are the
  rig's (the clients stand in for other machines and get only the CPU nobody else wants);
- 100 ``/api/stream`` clients (the old path, fanned out by the rig's own process).

Per phase, during a recorded run (a gentle sine under joint PD): the rig server's CPU [core]
(its own process: the pump, the bus publisher, uvicorn), nats-server's CPU per viewer-second,
the loop's period-error p99 from every recorded cycle, ``GET /api/state`` p99 at 10/s, then
20 ``POST /api/estop`` + reset pairs; and per viewer, the share of the rig's frames received.

    .venv/bin/python bench/bench_audience.py [--viewers 0 100 300 1000] [--streams 100]
        [--seconds 8]

Not measured here (yet): 3D viewers spread over edges (``flexlab edge``).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
import os
import platform
import shutil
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

from bench_server import (  # noqa: E402 - after the path set-up
    LECTURER,
    cpu_seconds,
    pct,
    start_server,
    state_probe,
    stream_clients,
)

NATS_PER_PROCESS = 250
CONNECT_S = 180.0  # [s] for every client of a phase to connect (bounded runtime)
GIVE_UP_S = 400.0  # [s] a client process ends by itself this long after it started
CLIENT_POLICY = "idle"  # set by --clients
SUBSCRIBE_S = 1.0  # [s] from the start signal to the window: the viewers subscribe meanwhile
STREAMS_PER_PROCESS = 25
ESTOP_PROBES = 20
STATE_HZ = 10.0


# --- the NATS viewers' processes ---------------------------------------------------------------
def nats_viewers(ws_url: str, n: int, bus: dict, start: Any, seconds: float,
                 out: mp.Queue, ready: Any) -> None:  # fmt: skip
    """n raw NATS-over-websocket clients (the protocol's text lines, no client library)."""
    import websockets

    subjects, viewer = bus["subjects"], bus["viewer"]
    connect = json.dumps({"user": viewer["user"], "pass": viewer["password"],
                          "verbose": False, "pedantic": False, "protocol": 1})  # fmt: skip
    hello = f"CONNECT {connect}\r\nPING\r\n".encode()
    # Subscribed at the start of the window only: a thousand viewers already drinking the
    # frames would starve the handshakes of the last ones in the same processes.
    subscribe = (f"SUB {subjects['samples']} 1\r\nSUB {subjects['state']} 2\r\n").encode()

    async def one() -> dict[str, Any]:
        frames = lost = states = 0
        last = None
        seqs: list[int] = []
        buf = b""
        try:
            async with websockets.connect(ws_url, max_size=None, compression=None,
                                          open_timeout=60) as ws:  # fmt: skip
                await ws.recv()  # INFO
                await ws.send(hello)
                ready.release()
                t_end = None
                give_up = time.monotonic() + GIVE_UP_S  # the parent may never start us
                while time.monotonic() < give_up:
                    if t_end is None and start.value > 0:
                        t_end = start.value + SUBSCRIBE_S + seconds
                        await ws.send(subscribe)
                    if t_end is not None and time.monotonic() >= t_end:
                        break
                    try:
                        data = await asyncio.wait_for(ws.recv(), 0.2)
                    except TimeoutError:
                        continue
                    buf += data if isinstance(data, bytes) else data.encode()
                    pos = 0  # parsed up to here (no copy of the rest per message)
                    while True:
                        eol = buf.find(b"\r\n", pos)
                        if eol < 0:
                            break
                        line = buf[pos:eol]
                        if line.startswith(b"MSG "):
                            parts = line.split()
                            size = int(parts[-1])
                            if len(buf) < eol + 2 + size + 2:
                                break
                            payload = buf[eol + 2 : eol + 2 + 24]  # '{"seq": N,' is enough
                            pos = eol + 2 + size + 2
                            if t_end is None or start.value == 0:
                                continue
                            if parts[2] == b"1":
                                seq = int(payload[8 : payload.index(b",")])
                                if last is not None and seq > last + 1:
                                    lost += seq - last - 1
                                last = seq
                                frames += 1
                                seqs.append(seq)
                            else:
                                states += 1
                            continue
                        pos = eol + 2
                        if line == b"PING":
                            await ws.send(b"PONG\r\n")
                    buf = buf[pos:]
        except (OSError, websockets.WebSocketException):
            pass  # cut off as a slow consumer: counted by what it got
        return {"frames": frames, "lost": lost, "states": states, "seqs": seqs}

    async def main() -> None:
        out.put(("nats", await asyncio.gather(*(one() for _ in range(n)))))

    asyncio.run(main())


def _idle(target: Any, cpus: set[int], policy: str, *args: Any) -> None:
    """The clients on ``cpus`` at SCHED_IDLE (the leftover CPU only: the figures are the
    rig's), or at nice 19 (``--clients nice``: a machine so loaded by others that idle
    clients would never run)."""
    if cpus:
        os.sched_setaffinity(0, cpus)
    try:
        if policy == "idle":
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        else:
            os.nice(19)
    except (AttributeError, OSError):
        os.nice(19)
    target(*args)


def _spawn(ctx: Any, target: Any, n: int, per: int, head: tuple, tail: tuple,
           cpus: set[int]) -> list[Any]:  # fmt: skip
    procs = []
    for first in range(0, n, per):
        p = ctx.Process(target=_idle,
                        args=(target, cpus, CLIENT_POLICY, *head, min(per, n - first), *tail))
        p.start()
        procs.append(p)
    return procs


# --- one phase ------------------------------------------------------------------------------
def phase(url: str, port: int, pid: int, auth: dict, n_nats: int, n_stream: int,
          seconds: float) -> dict[str, Any]:  # fmt: skip
    ctx = mp.get_context("spawn")
    out: mp.Queue = ctx.Queue()
    ready = ctx.Semaphore(0)
    start = ctx.Value("d", 0.0)
    httpx.post(url + "/api/reset", headers=auth)
    bus = httpx.get(url + "/api/bus").json()
    nats_pid = bus["server_pid"]
    loop_cpu = httpx.get(url + "/api/health").json().get("loop_cpu")
    cpus = set(os.sched_getaffinity(0)) - {loop_cpu} if loop_cpu is not None else set()
    procs = _spawn(ctx, nats_viewers, n_nats, NATS_PER_PROCESS, (bus["ws_url"],),
                   (bus, start, seconds, out, ready), cpus)  # fmt: skip
    procs += _spawn(ctx, stream_clients, n_stream, STREAMS_PER_PROCESS,
                    (f"ws://127.0.0.1:{port}/api/stream",), (start, seconds, 0.0, out, ready),
                    cpus)  # fmt: skip
    deadline = time.monotonic() + CONNECT_S
    for _ in range(n_nats + n_stream):
        if not ready.acquire(timeout=max(0.1, deadline - time.monotonic())):
            for p in procs:
                p.kill()
            raise RuntimeError(f"clients did not connect within {CONNECT_S} s")
    time.sleep(2.0)  # the connections settle
    start.value = time.monotonic()
    time.sleep(SUBSCRIBE_S)
    frames0 = httpx.get(url + "/api/bus").json()["stats"]["frames"]  # the last seq made
    cpu0 = (cpu_seconds(pid), cpu_seconds(nats_pid), time.monotonic())
    # The run outlasts the window by a second: the window is all "running".
    r = httpx.post(url + "/api/run", json={"duration_s": seconds + 1.0, "home": False},
                   headers=auth)
    r.raise_for_status()
    run_id = r.json()["run_id"]
    state_lat: list[float] = []
    stop = threading.Event()
    probe = threading.Thread(target=state_probe, args=(url, stop, state_lat, STATE_HZ))
    probe.start()
    # The clients' window, measured here over the same seconds.
    time.sleep(max(0.0, start.value + SUBSCRIBE_S + seconds - time.monotonic()))
    cpu1 = (cpu_seconds(pid), cpu_seconds(nats_pid), time.monotonic())
    frames_made = httpx.get(url + "/api/bus").json()["stats"]["frames"] - frames0
    stop.set()
    probe.join()
    while httpx.get(f"{url}/api/runs/{run_id}").json()["status"] in ("recording", "finishing"):
        time.sleep(0.1)  # the run's end, polled
    estop_lat = []
    with httpx.Client(base_url=url, headers=auth) as c:
        for _ in range(ESTOP_PROBES):
            t = time.monotonic()
            c.post("/api/estop").raise_for_status()
            estop_lat.append(time.monotonic() - t)
            c.post("/api/reset").raise_for_status()
    results = []
    deadline = time.monotonic() + CONNECT_S
    for _ in procs:  # starved clients may be slow to report: bounded, the rest killed
        try:
            results.append(out.get(timeout=max(0.1, deadline - time.monotonic())))
        except Exception:  # noqa: BLE001 - queue.Empty: reported as missing
            break
    for p in procs:
        p.join(5)
        if p.is_alive():
            p.kill()
    meta = httpx.get(f"{url}/api/runs/{run_id}").json()
    text = httpx.get(f"{url}/api/runs/{run_id}/data.csv").text
    header, _, body = text.partition("\n")
    names = [cell.split(" [", 1)[0] for cell in header.split(",")]
    data = np.loadtxt(body.splitlines(), delimiter=",", ndmin=2)
    pe = np.abs(data[:, names.index("period_error")])
    nats = [v for kind, res in (x for x in results if isinstance(x, tuple)) for v in res]
    streams = [c for res in results if isinstance(res, list) for c in res]
    wall = cpu1[2] - cpu0[2]
    # Per viewer, the share of the frames the rig made in the window (seq frames0+1 ..
    # frames0+frames_made) that it received (a frame counts once, whenever it arrived).
    lo, hi = frames0 + 1, frames0 + frames_made
    share = np.array([len({q for q in v["seqs"] if lo <= q <= hi}) for v in nats],
                     dtype=float) / max(frames_made, 1)  # fmt: skip
    return {
        "nats_viewers": n_nats,
        "streams": n_stream,
        "end_reason": meta.get("end_reason"),
        "pe_p99_ms": float(np.percentile(pe, 99)) * 1e3,
        "state_p99_ms": pct(state_lat, 99) * 1e3,
        "estop_p99_ms": pct(estop_lat, 99) * 1e3,
        "cpu_rig_core": (cpu1[0] - cpu0[0]) / wall,
        "cpu_nats_core": (cpu1[1] - cpu0[1]) / wall,
        "nats_ms_per_viewer_s": (cpu1[1] - cpu0[1]) / wall / n_nats * 1e3 if n_nats else 0.0,
        "frames_made_per_s": frames_made / wall,
        "viewer_share_median": float(np.median(share)) if nats else float("nan"),
        "viewer_share_min": float(share.min()) if nats else float("nan"),
        "viewers_at_95pct": int((share >= 0.95).sum()) if nats else 0,
        "stream_fps_min": float(min(c["frames"] for c in streams) / seconds) if streams else 0.0,
        "viewers_reported": len(nats),
    }


def report(rows: list[dict], load: tuple[float, float]) -> str:
    base = rows[0]
    lines = [
        f"{platform.node()}, {os.cpu_count()} CPUs, load {load[0]:.1f} → {load[1]:.1f}",
        "",
        "| phase | rig CPU [core] (Δ idle) | loop p99 [ms] (Δ) | state p99 [ms] "
        "| E-STOP p99 [ms] | nats-server CPU [core] / per viewer-s [ms] "
        "| frames per viewer: median / min share, ≥95 % | run |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        label = (f"{r['nats_viewers']} NATS viewers" if r["nats_viewers"]
                 else f"{r['streams']} /api/stream" if r["streams"] else "idle")  # fmt: skip
        share = (f"{r['viewer_share_median']:.2f} / {r['viewer_share_min']:.2f}, "
                 f"{r['viewers_at_95pct']}") if r["nats_viewers"] else "–"  # fmt: skip
        lines.append(
            f"| {label} | {r['cpu_rig_core']:.3f} ({r['cpu_rig_core'] - base['cpu_rig_core']:+.3f})"
            f" | {r['pe_p99_ms']:.3f} ({r['pe_p99_ms'] - base['pe_p99_ms']:+.3f})"
            f" | {r['state_p99_ms']:.1f} | {r['estop_p99_ms']:.1f}"
            f" | {r['cpu_nats_core']:.3f} / {r['nats_ms_per_viewer_s']:.3f} | {share}"
            f" | {r['end_reason']} |"
        )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--viewers", type=int, nargs="+", default=[0, 100, 300, 1000])
    ap.add_argument("--streams", type=int, default=100)
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--clients", choices=["idle", "nice"], default="idle",
                    help="the clients' scheduling: SCHED_IDLE (default) or nice 19")  # fmt: skip
    args = ap.parse_args()
    global CLIENT_POLICY
    CLIENT_POLICY = args.clients
    load0 = os.getloadavg()[0]
    data_dir = Path(tempfile.mkdtemp(prefix="bench-audience-"))
    proc, url, port = start_server(data_dir, 50.0)
    rows = []
    try:
        auth = {"Authorization": f"Bearer {LECTURER}"}
        httpx.put(url + "/api/controller", json={"name": "joint_pd"}, headers=auth
                  ).raise_for_status()  # fmt: skip
        sine = {"kind": "sine", "amplitude": 0.2, "frequency_hz": 0.5}
        httpx.put(url + "/api/reference", json=sine, headers=auth).raise_for_status()
        time.sleep(3.0)  # warm-up
        phases = [(n, 0) for n in args.viewers]
        if args.streams:
            phases.append((0, args.streams))
        for n_nats, n_stream in phases:
            r = phase(url, port, proc.pid, auth, n_nats, n_stream, args.seconds)
            print(json.dumps(r), flush=True)
            rows.append(r)
    finally:
        proc.send_signal(2)
        proc.wait(30)
        shutil.rmtree(data_dir, ignore_errors=True)
    print(report(rows, (load0, os.getloadavg()[0])))


if __name__ == "__main__":
    main()
