"""3D-view load: what each viewer of the viser scene costs the server's process.

A ``BeamScene`` (the server's own, in this process) is fed a moving beam at the server's scene
rate (30 samples/s, like ``Settings.scene_hz``). A child process opens N scripted viewers (real
websockets; each sends a camera message as a browser does, so viser counts it as a client) and
counts the bytes and frames each receives. Measured in this process over a window: CPU time
(``time.process_time``: viser's thread, its event loop, the render thread and, with
``--relay``, the uvicorn relay), minus the same window with no viewer, per viewer-second.

    .venv/bin/python bench/bench_viewers.py [--viewers 10 30] [--seconds 5] [--relay] [--process]

``--process`` runs the scene as a ``SceneProcess`` reading a shared ring (written here at
200 rows/s, as a loop would): its CPU is then measured apart from the server's.

100 viewers on a 2-core VM shared with other work would measure the machine more than the
scene: the runs use 10 and 30 and the report extrapolates linearly (per-viewer cost is flat
in N as long as one core is not saturated; the table says where that stops holding).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import os
import platform
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SCENE_HZ = 30.0  # samples per second handed to the scene (Settings.scene_hz default)


# --- the viewers' process ----------------------------------------------------------------------
async def _viewer(url: str, protocol: str, stop_at: float, start_at: float, out: dict) -> None:
    import websockets

    from devkit.viewers import CAMERA_HELLO  # imported before the clock starts (viewers_child)

    async with websockets.connect(
        url, subprotocols=[websockets.Subprotocol(protocol)], max_size=None, compression=None
    ) as ws:
        await ws.send(CAMERA_HELLO)
        while True:
            remaining = stop_at - time.monotonic()
            if remaining <= 0:
                return
            try:
                data = await asyncio.wait_for(ws.recv(), remaining)
            except TimeoutError:
                return
            if time.monotonic() >= start_at:
                out["bytes"] += len(data)
                out["frames"] += 1


async def _viewers(url: str, protocol: str, n: int, warmup: float, seconds: float) -> list[dict]:
    start_at = time.monotonic() + warmup
    stop_at = start_at + seconds

    async def announce(line: str, at: float) -> None:
        await asyncio.sleep(max(0.0, at - time.monotonic()))
        print(line, flush=True)  # the parent's CPU window follows the viewers' own

    outs = [{"bytes": 0, "frames": 0} for _ in range(n)]
    await asyncio.gather(
        announce("start", start_at),
        announce("stop", stop_at),
        *(_viewer(url, protocol, stop_at, start_at, o) for o in outs),
    )
    return outs


def viewers_child(url: str, protocol: str, n: int, warmup: float, seconds: float) -> None:
    import devkit.viewers  # noqa: F401 - the imports take seconds on a loaded VM: before the clock

    outs = asyncio.run(_viewers(url, protocol, n, warmup, seconds))
    print(json.dumps(outs), flush=True)


# --- the server side ---------------------------------------------------------------------------
def _sample(t: float) -> dict[str, float]:
    """A moving beam: hub swinging, three modes ringing, gauges following."""
    return {
        "t": t,
        "hub_angle": 0.6 * math.sin(0.7 * t),
        "q_0": 0.01 * math.sin(9.0 * t),
        "q_1": 0.002 * math.sin(37.0 * t),
        "q_2": 0.0005 * math.sin(101.0 * t),
        "strain_0": 2e-4 * math.sin(9.0 * t),
        "strain_1": -1e-4 * math.sin(9.0 * t),
        "strain_2": 5e-5 * math.sin(37.0 * t),
        "reference": 0.5,
    }


class Feeder:
    """Hands ``_sample`` to the scene at SCENE_HZ (as the server's pump does), or with ``ring``
    writes rows into it at ``ring_hz`` (a loop's ring that a scene process reads)."""

    def __init__(self, scene: object, ring: object = None, layout: object = None) -> None:
        self.scene, self.ring, self.layout = scene, ring, layout
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> Feeder:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()

    def _run(self) -> None:
        rate = SCENE_HZ if self.ring is None else 200.0
        t0 = time.monotonic()
        k = 0
        while not self._stop.is_set():
            sample = _sample(k / rate)
            if self.ring is None:
                self.scene.update(sample)
            else:
                row = [0.0] * self.layout.width
                for name, value in sample.items():
                    row[self.layout.index[name]] = value
                self.ring.append(row)
            k += 1
            self._stop.wait(max(0.0, t0 + k / rate - time.monotonic()))


def _cpu_s(pid: int) -> float:
    """User + system CPU time [s] of a process, from /proc (Linux)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def measure(
    url: str, protocol: str, n: int, warmup: float, seconds: float, scene_pid: int | None
) -> dict:
    """CPU of this process (and of the scene's, when apart) and what each of ``n`` viewers
    received, over ``seconds``."""
    cmd = [sys.executable, __file__, "--child", url, protocol, str(n), str(warmup), str(seconds)]
    child = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, cwd=ROOT)
    assert child.stdout is not None
    if child.stdout.readline().strip() != "start":
        raise RuntimeError("the viewers' process did not start")
    c0, w0 = time.process_time(), time.monotonic()
    s0 = _cpu_s(scene_pid) if scene_pid else 0.0
    if child.stdout.readline().strip() != "stop":
        raise RuntimeError("the viewers' process did not finish")
    c1, w1 = time.process_time(), time.monotonic()
    s1 = _cpu_s(scene_pid) if scene_pid else 0.0
    out, _ = child.communicate(timeout=60)
    rows = json.loads(out) if n else []
    return {
        "viewers": n,
        "cpu_s_per_s": (c1 - c0) / (w1 - w0),
        "scene_cpu_s_per_s": (s1 - s0) / (w1 - w0),
        "kB_per_viewer_s": sum(r["bytes"] for r in rows) / max(n, 1) / seconds / 1e3,
        "frames_per_viewer_s": sum(r["frames"] for r in rows) / max(n, 1) / seconds,
    }


def run(counts: list[int], seconds: float, relay: bool, apart: bool) -> list[dict]:
    import viser

    from controlcore.model import FlexLinkModel
    from controlcore.params import FlexLinkParams
    from controlcore.ring import SampleRing
    from controlcore.signals import SampleLayout
    from devkit.viewers import relay_server
    from server.viz import BeamScene, RingRef, SceneColumns, SceneProcess

    protocol = f"viser-v{viser.__version__}"
    model = FlexLinkModel(FlexLinkParams.paper(), 3)
    layout = SampleLayout(n_gauges=3, n_modal=3)
    ring = SampleRing(1024, layout.width, shared=True)
    if apart:
        scene = SceneProcess(model, RingRef.of(ring), SceneColumns.from_schema(layout))
        feeder, scene_pid = Feeder(scene, ring, layout), scene._proc.pid
    else:
        scene = BeamScene(model, port=0, max_fps=60.0)
        feeder, scene_pid = Feeder(scene), None
    rows = []
    try:
        with feeder:
            url = f"ws://127.0.0.1:{scene.port}"
            served = contextlib.ExitStack()
            if relay:
                base, _ = served.enter_context(relay_server(scene, 1000))
                url = f"{base}/viser"
            idle = measure(url, protocol, 0, 1.0, seconds, scene_pid)
            for n in counts:
                row = measure(url, protocol, n, 3.0, seconds, scene_pid)
                both = row["cpu_s_per_s"] + row["scene_cpu_s_per_s"]
                both_idle = idle["cpu_s_per_s"] + idle["scene_cpu_s_per_s"]
                row["cpu_ms_per_viewer_s"] = (row["cpu_s_per_s"] - idle["cpu_s_per_s"]) * 1e3 / n
                row["total_ms_per_viewer_s"] = (both - both_idle) * 1e3 / n
                rows.append(row)
            served.close()
    finally:
        scene.close()
        ring.close()
    return [idle, *rows]


def report(rows: list[dict], relay: bool, apart: bool, seconds: float) -> str:
    load = os.getloadavg()
    path = "viewer ↔ relay (uvicorn) ↔ viser" if relay else "viewer ↔ viser directly"
    where = "in its own process (SceneProcess)" if apart else "in the server's process"
    lines = [
        f"3D view {where}, {path}; {seconds:g} s windows; Python {platform.python_version()}, "
        f"{os.cpu_count()} CPUs, load average {load[0]:.1f} at the end",
        "",
        "| viewers | server process [core] | scene process [core] | server CPU per viewer "
        "[ms/s] | all CPU per viewer [ms/s] | per viewer [kB/s] | frames per viewer [1/s] |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['viewers']} | {r['cpu_s_per_s']:.3f} | {r['scene_cpu_s_per_s']:.3f} | "
            f"{r.get('cpu_ms_per_viewer_s', 0.0):.2f} | {r.get('total_ms_per_viewer_s', 0.0):.2f} "
            f"| {r['kB_per_viewer_s']:.1f} | {r['frames_per_viewer_s']:.1f} |"
        )
    per = [r["cpu_ms_per_viewer_s"] for r in rows[1:]]
    if per:
        lines += [
            "",
            f"Extrapolated linearly to 100 viewers from the worst row: "
            f"{max(0.0, max(per)) * 100 / 1e3:.2f} core of the server's process.",
        ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "--child":
        url, protocol, n, warmup, seconds = argv[1:6]
        viewers_child(url, protocol, int(n), float(warmup), float(seconds))
        return 0
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--viewers", type=int, nargs="+", default=[10, 30])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--relay", action="store_true", help="through the console's /viser relay")
    ap.add_argument("--process", action="store_true", help="the scene in a SceneProcess")
    args = ap.parse_args(argv)
    rows = run(args.viewers, args.seconds, args.relay, args.process)
    print(report(rows, args.relay, args.process, args.seconds))
    return 0


if __name__ == "__main__":
    sys.exit(main())
