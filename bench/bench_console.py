"""Frame rate of the console's strip charts in headless Chromium (issue 6: ≥ 30 frames/s).

A real server (sim rig, a 0.3 rad sine running) and Debian's chromium driven by Playwright, as
in the browser tests. For each configuration one tab is opened and, after a warm-up (3 s; 10 s
with the 3D view, whose frame pacer needs a few seconds to settle), the page's own counters
are read over a 5 s window: chart frames drawn per second, the median time the four charts
took to record one frame, and the frames the 3D view was let draw. The recording time is the
console's script; the rest of a frame is the browser rasterising and compositing (in
software, here).

Run:  .venv/bin/python bench/bench_console.py [--write]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from bench_simulate import write_section  # noqa: E402

from devkit.browser import CHROMIUM_ARGS, niced_chromium  # noqa: E402
from devkit.live_server import start_server  # noqa: E402

CONFIGS = [  # (label, viewport, 3D view on)
    ("1280×720, charts only (3D view hidden)", (1280, 720), False),
    ("1920×1080, charts only (3D view hidden)", (1920, 1080), False),
    ("1280×720, charts + viser 3D view (SwiftShader WebGL)", (1280, 720), True),
    ("1920×1080, charts + viser 3D view (SwiftShader WebGL)", (1920, 1080), True),
]


def _start_sine(url: str) -> None:
    with httpx.Client(base_url=url, timeout=10.0) as api:
        token = api.post("/api/lease", json={"name": "bench"}).json()["token"]
        auth = {"Authorization": f"Bearer {token}"}
        api.put("/api/reference", json={"kind": "sine", "amplitude": 0.3, "frequency_hz": 0.5},
                headers=auth).raise_for_status()  # fmt: skip
        api.post("/api/run", json={}, headers=auth).raise_for_status()


def main() -> None:
    from playwright.sync_api import sync_playwright

    ap = argparse.ArgumentParser()
    ap.add_argument("--write", action="store_true", help="update bench/RESULTS.md")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        server = start_server(Path(tmp))
        try:
            _start_sine(server.url)
            with sync_playwright() as pw:
                browser = pw.chromium.launch(
                    executable_path=str(niced_chromium(Path(tmp))), args=CHROMIUM_ARGS
                )
                for label, (width, height), view_3d in CONFIGS:
                    ctx = browser.new_context(viewport={"width": width, "height": height})
                    if not view_3d:
                        ctx.add_init_script("localStorage.setItem('flexlab.view3d', 'off')")
                    page = ctx.new_page()
                    page.goto(server.url + "/")
                    page.wait_for_function("document.body.dataset.ready === '1'", timeout=60_000)
                    # Warm-up (the 3D client loads, its pacer settles), not a synchronisation.
                    time.sleep(10.0 if view_3d else 3.0)
                    counts = "[flexlab.stats.chartFrames, flexlab.pacer.frames]"
                    (f0, v0), t0 = page.evaluate(counts), time.monotonic()
                    time.sleep(5.0)  # the measuring window
                    (f1, v1), dt = page.evaluate(counts), time.monotonic() - t0
                    fps, view_fps = (f1 - f0) / dt, (v1 - v0) / dt
                    draw = page.evaluate("flexlab.drawMsMedian()")
                    rows.append((label, fps, draw, view_fps if view_3d else None))
                    print(f"{label}: {fps:.1f} frames/s, draw median {draw:.1f} ms, "
                          f"3D view {view_fps:.1f} frames/s", flush=True)  # fmt: skip
                    ctx.close()
                browser.close()
        finally:
            server.stop(20.0)
    lines = [
        "| configuration (one tab, sine running) | chart frames/s | chart script median [ms] "
        "| 3D view frames/s |",
        "|---|---|---|---|",
        *(
            f"| {label} | {fps:.1f} | {draw:.1f} | {'–' if v is None else f'{v:.1f}'} |"
            for label, fps, draw, v in rows
        ),
    ]
    header = (
        f"`bench/bench_console.py`: Debian chromium (headless, software compositing) on the same "
        f"2-vCPU machine as the server — pinned, as in the browser tests, to the CPU the control "
        f"loop leaves to the server — {time.strftime('%Y-%m-%d')}. Goal (issue 6): ≥ 30 "
        "frames/s. The script column is the charts' own JavaScript per frame; the rest of a "
        "frame is Chromium rasterising and compositing the page in software, on that one CPU "
        "with the server and SwiftShader's WebGL. The 3D view shares the page's renderer "
        "thread; its frame pacer (`web/js/pacer.js`) lets it draw only as often as leaves the "
        "charts their 30 frames/s, so on this machine without a GPU it draws less often than "
        "the server's 30 updates/s; with hardware WebGL the pacer stays at the display rate."
    )
    print("\n".join(lines))
    if args.write:
        write_section("Console", header + "\n\n" + "\n".join(lines))


if __name__ == "__main__":
    main()
