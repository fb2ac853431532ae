"""Frame rate of the console's strip charts in headless Chromium (issue 6: ≥ 30 frames/s).

A real server (sim rig, a 0.3 rad sine running) and Debian's chromium driven by Playwright, as
in the browser tests. For each configuration one tab is opened and, after a 3 s warm-up, the
page's own counters are read over a 5 s window: frames drawn per second and the median time
the four charts took to draw one frame. The 2-D canvas's drawing time is the console's own
cost; the frame rate is also bounded by the browser's compositing (software, here).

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
sys.path.insert(0, str(ROOT / "tests" / "e2e"))

from bench_simulate import write_section  # noqa: E402
from browser_harness import (  # noqa: E402
    CHROMIUM_ARGS,
    niced_chromium,
    start_server,
    stop_server,
)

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
                    time.sleep(3.0)  # warm-up (the 3D client loads), not a synchronisation
                    f0 = page.evaluate("flexlab.stats.chartFrames")
                    t0 = time.monotonic()
                    time.sleep(5.0)  # the measuring window
                    f1 = page.evaluate("flexlab.stats.chartFrames")
                    fps = (f1 - f0) / (time.monotonic() - t0)
                    draw = page.evaluate("flexlab.drawMsMedian()")
                    rows.append((label, fps, draw))
                    print(f"{label}: {fps:.1f} frames/s, draw median {draw:.1f} ms", flush=True)
                    ctx.close()
                browser.close()
        finally:
            stop_server(server)
    lines = [
        "| configuration (one tab, sine running) | chart frames/s | chart draw median [ms] |",
        "|---|---|---|",
        *(f"| {label} | {fps:.1f} | {draw:.1f} |" for label, fps, draw in rows),
    ]
    header = (
        f"`bench/bench_console.py`: Debian chromium (headless, software compositing) on the same "
        f"2-vCPU machine as the server — pinned, as in the browser tests, to the CPU the control "
        f"loop leaves to the server — {time.strftime('%Y-%m-%d')}. Goal (issue 6): ≥ 30 "
        "frames/s. The charts' own drawing is the median column; the rest of a frame is "
        "Chromium rasterising and compositing the page in software, which grows with the "
        "window's pixels and shares that one CPU with the server and SwiftShader's WebGL."
    )
    print("\n".join(lines))
    if args.write:
        write_section("Console", header + "\n\n" + "\n".join(lines))


if __name__ == "__main__":
    main()
