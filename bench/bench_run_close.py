"""What closing a recorded run costs everyone else on the server.

When a run ends, the server reads its CSV back to compute the run's metrics and to build its
binary column file. That work runs in a worker thread, but it shares the server's interpreter
(and its GIL) with the event loop that answers ``/api/state``, ``/api/estop`` and feeds the
stream. Any single call that holds the GIL for long, such as one ``numpy.loadtxt`` over a
whole run, freezes all of them for that long.

One real server (default settings, the lecturer's token, the loop in its own process). Per run
length: a recorded run of that many seconds (no homing first) while a prober sends
``GET /api/state`` every 10 ms and a websocket client reads the stream. The baseline is the same
probe while the run records (same process, same run); the *close* window is the 4 s after
``/api/state`` first shows the recording closed.

    .venv/bin/python bench/bench_run_close.py [--seconds 10 60]
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

from bench_server import LECTURER, start_server  # noqa: E402 - after the path set-up

CLOSE_WINDOW_S = 4.0  # [s] after the recording closes: metrics, sidecar, metadata
PROBE_EVERY_S = 0.01


def _stream_gaps(ws_url: str, stop: threading.Event, out: list[float]) -> None:
    """Arrival times [s, monotonic] of every stream frame."""
    from websockets.sync.client import connect

    with connect(ws_url, max_size=None, compression=None) as ws:
        while not stop.is_set():
            try:
                ws.recv(timeout=1.0)
            except TimeoutError:
                continue
            out.append(time.monotonic())


def one_run(url: str, seconds: float) -> dict[str, float]:
    auth = {"Authorization": f"Bearer {LECTURER}"}
    with httpx.Client(base_url=url, timeout=60.0) as c:
        c.post("/api/reset", headers=auth).raise_for_status()
        probes: list[tuple[float, float, bool]] = []  # (sent at, latency, recording)
        frames: list[float] = []
        stop = threading.Event()
        ws_url = url.replace("http://", "ws://") + "/api/stream"
        streamer = threading.Thread(target=_stream_gaps, args=(ws_url, stop, frames))
        streamer.start()
        r = c.post("/api/run", json={"duration_s": seconds, "home": False}, headers=auth)
        r.raise_for_status()
        closed_at = None
        with httpx.Client(base_url=url, timeout=60.0) as p:
            while closed_at is None or time.monotonic() < closed_at + CLOSE_WINDOW_S:
                t = time.monotonic()
                state = p.get("/api/state").json()
                recording = state["recording"].get("run_id") is not None
                probes.append((t, time.monotonic() - t, recording))
                if closed_at is None and not recording and any(x[2] for x in probes):
                    closed_at = t
                time.sleep(max(0.0, t + PROBE_EVERY_S - time.monotonic()))
        stop.set()
        streamer.join()
    during = np.array([lat for t, lat, rec in probes if rec]) * 1e3
    close = np.array([lat for t, lat, rec in probes if t >= closed_at]) * 1e3
    f = np.array(frames)
    gaps_during = np.diff(f[f < closed_at]) * 1e3
    gaps_close = np.diff(f[f >= closed_at - 0.1]) * 1e3
    return {
        "seconds": seconds,
        "state_p99_during": float(np.percentile(during, 99)),
        "state_max_during": float(during.max()),
        "state_max_close": float(close.max()),
        "gap_max_during": float(gaps_during.max()),
        "gap_max_close": float(gaps_close.max()),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, nargs="+", default=[10.0, 60.0])
    args = ap.parse_args()
    data_dir = Path(tempfile.mkdtemp(prefix="bench-close-"))
    proc, url, _ = start_server(data_dir, 50.0)
    try:
        time.sleep(3.0)  # the loop and the server settle after start
        rows = [one_run(url, s) for s in args.seconds]
    finally:
        proc.send_signal(2)
        proc.wait(30)
        shutil.rmtree(data_dir, ignore_errors=True)
    print(f"`bench/bench_run_close.py`, Python {platform.python_version()}, "
          f"{os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}\n")  # fmt: skip
    print("| run [s] | state p99 / max while recording [ms] | state max at the close [ms] | "
          "ratio | stream gap max while recording / at the close [ms] |")  # fmt: skip
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['seconds']:g} | {r['state_p99_during']:.1f} / {r['state_max_during']:.1f} "
              f"| {r['state_max_close']:.1f} | {r['state_max_close'] / r['state_p99_during']:.1f} "
              f"| {r['gap_max_during']:.0f} / {r['gap_max_close']:.0f} |")  # fmt: skip


if __name__ == "__main__":
    main()
