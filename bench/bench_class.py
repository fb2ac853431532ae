"""A class's worth of viewers (issue 16): 100 viewers of the 3D view plus 100 stream clients.

One real server (subprocess, default settings: loop in its own process on its own CPU, sim
rig, viser scene on, the console's ``/viser`` relay), measured twice in the same process:

- idle: nothing connected (the baseline of every ratio);
- class: N scripted 3D viewers on ``WS /viser`` (each sends a camera message, as a browser
  does, so viser serves it as a client) and M websocket stream clients at full rate, all in
  separate client processes on the same machine, kept off the loop's CPU (they stand in for
  the students' own computers).

Per phase, while a recorded 10 s run follows a gentle sine (0.2 rad, 0.5 Hz) under joint PD
(the beam moves, so the scene has frames to send; a stall cannot destabilise it): the loop's
period error from every recorded cycle, ``GET /api/state`` latency at 10 requests/s, the
frames each viewer received; then, with everybody still connected, 20 ``POST /api/estop``
+ reset pairs and their latency.

    .venv/bin/python bench/bench_class.py [--viewers 100] [--streams 100] [--seconds 10]

Goals (issue 16): e-stop p99 < 50 ms, state p99 < 30 ms, loop period-error p99 within 0.1 ms
of idle, the scene at >= 25 frames/s per viewer.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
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
    clock_offset,
    cpu_seconds,
    loop_pid,
    pct,
    start_server,
    state_probe,
    stream_clients,
    until_complete,
)

VIEWERS_PER_PROCESS = 50
STREAMS_PER_PROCESS = 25
ESTOP_PROBES = 20
STATE_HZ = 10.0  # [1/s] state probes during the run


def viewers(url: str, n: int, start: Any, seconds: float, out: mp.Queue, ready: Any) -> None:
    """n scripted 3D viewers in one asyncio process; frames counted over the window."""
    import websockets

    from devkit.viewers import CAMERA_HELLO, VISER_PROTOCOL

    async def one() -> dict[str, int]:
        frames = size = 0
        async with websockets.connect(
            url, subprotocols=[websockets.Subprotocol(VISER_PROTOCOL)], max_size=None,
            compression=None, open_timeout=60,
        ) as ws:  # fmt: skip
            await ws.send(CAMERA_HELLO)
            ready.release()
            while start.value == 0.0 or time.monotonic() < start.value:
                # A scene at rest sends nothing: never block past the window's start.
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(ws.recv(), 0.2)
            t_end = start.value + seconds
            while (left := t_end - time.monotonic()) > 0:
                try:
                    data = await asyncio.wait_for(ws.recv(), left)
                except TimeoutError:
                    break
                frames += 1
                size += len(data)
        return {"frames": frames, "bytes": size}

    async def main() -> None:
        out.put(("viewers", await asyncio.gather(*(one() for _ in range(n)))))

    asyncio.run(main())


def _off_the_loop(cpus: set[int], target: Any, *args: Any) -> None:
    """Run ``target`` on ``cpus`` only: the clients stand in for other machines, so they keep
    off the CPU the server gave its control loop (as the browser tests' chromium does)."""
    if cpus:
        os.sched_setaffinity(0, cpus)
    target(*args)


def _spawn(ctx: Any, target: Any, n: int, per: int, args: tuple, cpus: set[int]) -> list[Any]:
    procs = []
    for first in range(0, n, per):
        p = ctx.Process(target=_off_the_loop,
                        args=(cpus, target, args[0], min(per, n - first), *args[1:]))  # fmt: skip
        p.start()
        procs.append(p)
    return procs


def phase(url: str, port: int, pid: int, auth: dict, n_view: int, n_stream: int,
          seconds: float) -> dict[str, Any]:  # fmt: skip
    ctx = mp.get_context("spawn")
    out: mp.Queue = ctx.Queue()
    ready = ctx.Semaphore(0)
    start = ctx.Value("d", 0.0)
    window = seconds + 8.0  # the run, its closing, then the e-stop probes
    # The sim rig at rest before anyone connects: a model change restarts the 3D scene, which
    # closes its viewers (1012).
    httpx.post(url + "/api/reset", headers=auth)
    httpx.put(url + "/api/model", json={}, headers=auth, timeout=30).raise_for_status()
    offset = clock_offset(url)
    loop_cpu = httpx.get(url + "/api/health").json().get("loop_cpu")
    cpus = set(os.sched_getaffinity(0)) - {loop_cpu} if loop_cpu is not None else set()
    procs = _spawn(ctx, viewers, n_view, VIEWERS_PER_PROCESS,
                   (f"ws://127.0.0.1:{port}/viser", start, window, out, ready), cpus)  # fmt: skip
    stream_url = f"ws://127.0.0.1:{port}/api/stream"
    procs += _spawn(ctx, stream_clients, n_stream, STREAMS_PER_PROCESS,
                    (stream_url, start, window, offset, out, ready), cpus)  # fmt: skip
    for _ in range(n_view + n_stream):
        if not ready.acquire(timeout=120):
            raise RuntimeError("clients did not connect")
    time.sleep(2.0)  # let the connections settle before measuring
    lp = loop_pid(pid)
    cpu0 = (cpu_seconds(pid), time.monotonic())
    start.value = time.monotonic()
    r = httpx.post(url + "/api/run", json={"duration_s": seconds, "home": False}, headers=auth)
    r.raise_for_status()
    run_id = r.json()["run_id"]
    state_lat: list[float] = []
    stop = threading.Event()
    probe = threading.Thread(target=state_probe, args=(url, stop, state_lat, STATE_HZ))
    probe.start()
    while httpx.get(f"{url}/api/runs/{run_id}").json()["status"] in ("recording", "finishing"):
        time.sleep(0.1)
    stop.set()
    probe.join()
    cpu1 = (cpu_seconds(pid), time.monotonic())
    estop_lat = []
    with httpx.Client(base_url=url, headers=auth) as c:
        for _ in range(ESTOP_PROBES):
            t = time.monotonic()
            c.post("/api/estop").raise_for_status()
            estop_lat.append(time.monotonic() - t)
            c.post("/api/reset").raise_for_status()
    left_in_window = start.value + window - time.monotonic()
    results = [out.get(timeout=120) for _ in procs]
    for p in procs:
        p.join(30)
    meta = httpx.get(f"{url}/api/runs/{run_id}").json()
    text = httpx.get(f"{url}/api/runs/{run_id}/data.csv").text
    header, _, body = text.partition("\n")
    names = [cell.split(" [", 1)[0] for cell in header.split(",")]
    data = np.loadtxt(body.splitlines(), delimiter=",", ndmin=2)
    pe = np.abs(data[:, names.index("period_error")])
    views = [v for kind, res in (x for x in results if x[0] == "viewers") for v in res]
    streams = [c for res in results if isinstance(res, list) for c in res]
    fps = np.array([v["frames"] for v in views], dtype=float) / window
    return {
        "viewers": n_view,
        "streams": n_stream,
        "end_reason": meta.get("end_reason"),
        "cycles": int(data.shape[0]),
        "pe_p99": float(np.percentile(pe, 99)),
        "pe_max": float(pe.max()),
        "state_p50": pct(state_lat, 50),
        "state_p99": pct(state_lat, 99),
        "estop_p50": float(np.percentile(estop_lat, 50)),
        "estop_p99": float(np.percentile(estop_lat, 99)),
        "estop_in_window": left_in_window > 0,
        "viewer_fps_mean": float(fps.mean()) if views else 0.0,
        "viewer_fps_min": float(fps.min()) if views else 0.0,
        "viewer_kB_s": float(np.mean([v["bytes"] for v in views]) / window / 1e3) if views else 0.0,
        "stream_fps_min": float(min(c["frames"] for c in streams) / window) if streams else 0.0,
        "stream_lost": int(sum(c["lost"] for c in streams)),
        "cpu_server": (cpu1[0] - cpu0[0]) / (cpu1[1] - cpu0[1]),
        "loop_pid": lp,
    }


def report(rows: list[dict], load: tuple[float, float]) -> str:
    base = rows[0]
    lines = [
        f"`bench/bench_class.py`, {time.strftime('%Y-%m-%d')}, "
        f"Python {platform.python_version()}, {os.cpu_count()} CPUs, "
        f"load average {load[0]:.1f} at the start and {load[1]:.1f} at the end.",
        "",
        "| phase | loop period error p99 / max [ms] | p99 − idle [ms] "
        "| GET /api/state p50 / p99 [ms] | POST /api/estop p50 / p99 [ms] "
        "| frames/s per viewer mean (min) | kB/s per viewer "
        "| stream frames/s (min), lost | server CPU [core] | run ended (attempts) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        label = "idle" if not (r["viewers"] or r["streams"]) else (
            f"{r['viewers']} viewers + {r['streams']} streams")  # fmt: skip
        view = f"{r['viewer_fps_mean']:.1f} ({r['viewer_fps_min']:.1f})" if r["viewers"] else "–"
        stream = f"{r['stream_fps_min']:.1f}, {r['stream_lost']}" if r["streams"] else "–"
        lines.append(
            f"| {label} | {r['pe_p99'] * 1e3:.3f} / {r['pe_max'] * 1e3:.2f} | "
            f"{(r['pe_p99'] - base['pe_p99']) * 1e3:+.3f} | "
            f"{r['state_p50'] * 1e3:.1f} / {r['state_p99'] * 1e3:.1f} | "
            f"{r['estop_p50'] * 1e3:.1f} / {r['estop_p99'] * 1e3:.1f} | {view} | "
            f"{r['viewer_kB_s']:.1f} | {stream} | {r['cpu_server']:.2f} | "
            f"{r['end_reason']} ({r['attempts']}) |"
        )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--viewers", type=int, default=100)
    ap.add_argument("--streams", type=int, default=100)
    ap.add_argument("--seconds", type=float, default=10.0)
    args = ap.parse_args()
    load0 = os.getloadavg()[0]
    data_dir = Path(tempfile.mkdtemp(prefix="bench-class-"))
    proc, url, port = start_server(data_dir, 50.0)
    rows = []
    try:
        auth = {"Authorization": f"Bearer {LECTURER}"}  # the lecturer operates at any time
        # A gentle sine under joint PD: the beam moves, so the scene has frames to send (a
        # beam at rest sends none), and a stall on a starved host cannot destabilise it.
        pd = {"name": "joint_pd"}
        httpx.put(url + "/api/controller", json=pd, headers=auth).raise_for_status()
        sine = {"kind": "sine", "amplitude": 0.2, "frequency_hz": 0.5}
        httpx.put(url + "/api/reference", json=sine, headers=auth).raise_for_status()
        time.sleep(3.0)  # warm-up: the loop and viser settle after start
        for n_view, n_stream in ((0, 0), (args.viewers, args.streams)):
            rows.append(until_complete(
                lambda v=n_view, m=n_stream: phase(url, port, proc.pid, auth, v, m, args.seconds)
            ))  # fmt: skip
    finally:
        proc.send_signal(2)
        proc.wait(30)
        shutil.rmtree(data_dir, ignore_errors=True)
    print(report(rows, (load0, os.getloadavg()[0])))


if __name__ == "__main__":
    main()
