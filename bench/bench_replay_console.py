"""Replay in the console (issue 17): time to first frame of a 600 s replay, and page memory.

A real server (devkit/live_server.py) serves a data directory holding two synthetic
runs written by the recorder (``bench_replay.make_run``): a 10 s run (the baseline) and a
600 s × 1 kHz run (600,000 rows). Headless chromium (the system's, niced and pinned off the
loop's CPU as in the browser tests) opens the console with its 3D view off (the 3D view's
cost does not depend on the run's length) and, in a fresh browser context per case, presses
the run's Replay button.

Per case:
- first frame [ms]: from the press to the first chart frame drawn from the replay's rows
  (``flexlab.replay().firstFrameMs``: info request, first 5 s window, assembly, one draw);
- data fetched: rows and bytes (float64) the page holds, against the run's CSV on disk;
- JS heap [MB]: ``JSHeapUsedSize`` from CDP ``Performance.getMetrics`` after a forced GC
  (``HeapProfiler.collectGarbage``), on the live page before the press (the page's own
  baseline) and after the first frame, then after a seek to the run's middle and its frame.

Cases, in this order: 10 s run, first open (its column sidecar built by that request);
600 s run, first open (the same, for 600,000 rows: a CSV parse on the server); the same two
again in new contexts (sidecars there: what every later viewer gets).

Run:  .venv/bin/python bench/bench_replay_console.py [--seconds 600] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_replay import make_run  # noqa: E402

from devkit.browser import CHROMIUM, CHROMIUM_ARGS, niced_chromium  # noqa: E402
from devkit.live_server import start_server  # noqa: E402

VIEWPORT = {"width": 1280, "height": 720}
MB = 1e6


def _heap_mb(cdp: Any) -> tuple[float, float]:
    """The page's JS heap after a GC [MB]: ``JSHeapUsedSize`` (Performance.getMetrics), and
    it plus the ArrayBuffer backing stores (``Runtime.getHeapUsage``): a replay's rows are
    Float64Arrays, whose bytes live outside the JS heap proper."""
    cdp.send("HeapProfiler.collectGarbage")
    metrics = {m["name"]: m["value"] for m in cdp.send("Performance.getMetrics")["metrics"]}
    usage = cdp.send("Runtime.getHeapUsage")
    backing = float(usage.get("backingStorageSize", 0.0))
    return metrics["JSHeapUsedSize"] / MB, (metrics["JSHeapUsedSize"] + backing) / MB


def _wait(page: Any, expression: str, timeout_ms: float = 180_000) -> None:
    page.wait_for_function(expression, polling=50, timeout=timeout_ms)


def replay_case(browser: Any, url: str, run_id: int, csv_bytes: int) -> dict[str, Any]:
    """One fresh context: the live page, then Replay of ``run_id``; figures of the case."""
    context = browser.new_context(viewport=VIEWPORT)
    context.add_init_script("localStorage.setItem('flexlab.view3d', 'off')")
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(f"{url}/?fps=30")
    _wait(page, "document.body.dataset.ready === '1'", 60_000)
    cdp = context.new_cdp_session(page)
    cdp.send("Performance.enable")
    _wait(page, f"document.querySelector('table.runs tr[data-run-id=\"{run_id}\"]')")
    heap_live = _heap_mb(cdp)
    page.locator(f'table.runs tr[data-run-id="{run_id}"] button:has-text("Replay")').dispatch_event(
        "click"
    )
    _wait(page, f"flexlab.replay().run_id === {run_id} && flexlab.replay().firstFrameMs > 0")
    first = page.evaluate("flexlab.replay()")
    heap_first = _heap_mb(cdp)
    # Pause, then seek to the middle: a window fetched there, the ones at the start dropped.
    page.evaluate("flexlab.replay().playing && document.querySelector('#replay-play').click()")
    mid = page.evaluate("flexlab.panels.replay.run.duration_s / 2")
    page.evaluate(
        "(t) => { const s = document.querySelector('#replay-scrub'); s.value = String(t);"
        " s.dispatchEvent(new Event('input')); }",
        mid,
    )
    frames = page.evaluate("flexlab.stats.chartFrames")
    _wait(
        page,
        f"flexlab.panels.replay.source.covers({mid}) && flexlab.stats.chartFrames > {frames} + 2",
    )
    seek = page.evaluate("flexlab.replay()")
    heap_seek = _heap_mb(cdp)
    context.close()
    return {
        "run_id": run_id,
        "first_frame_ms": first["firstFrameMs"],
        "rows_held": seek["loaded_rows"],
        "bytes_fetched": seek["bytesFetched"],
        "chunks_fetched": seek["chunksFetched"],
        "csv_bytes": csv_bytes,
        "heap_live_mb": heap_live,
        "heap_first_mb": heap_first,
        "heap_seek_mb": heap_seek,
        "overview_points": seek.get("overviewPoints"),
        "errors": errors,
    }


def render(rows: list[tuple[str, dict[str, Any]]], args: Any, load: tuple[float, ...]) -> str:
    base = {name: r for name, r in rows}
    ref = base["10 s run, sidecar there"]
    head = (
        "| case | first frame [ms] | vs 10 s run | JS heap + array buffers: live → first frame "
        "→ after seek [MB] | rows held | data fetched [MB] | run's CSV [MB] |\n"
        "|---|---|---|---|---|---|---|"
    )
    lines = [head]
    for name, r in rows:
        ratio = r["first_frame_ms"] / ref["first_frame_ms"]
        heap = " → ".join(
            f"{r[k][1]:.1f}" for k in ("heap_live_mb", "heap_first_mb", "heap_seek_mb")
        )
        lines.append(
            f"| {name} | {r['first_frame_ms']:.0f} | {ratio:.2f} | {heap}"
            f" | {r['rows_held']:,} | {r['bytes_fetched'] / MB:.2f} | {r['csv_bytes'] / MB:.0f} |"
        )
    note = (
        f"Chromium {CHROMIUM} headless (3D view off), 1280×720, ?fps=30; Python "
        f"{platform.python_version()}, {platform.machine()}, {time.strftime('%Y-%m-%d')}; "
        f"load average {load[0]:.1f} at the start. "
        f"`bench/bench_replay_console.py --seconds {args.seconds:g}`."
    )
    return "\n".join(lines) + "\n\n" + note + "\n"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=600.0, help="the long run's length [s]")
    ap.add_argument("--json", type=Path, help="also write the figures here")
    args = ap.parse_args()
    from playwright.sync_api import sync_playwright

    tmp = Path(tempfile.mkdtemp(prefix="bench-replay-console-"))
    try:
        data = tmp / "data"
        data.mkdir()
        t0 = time.perf_counter()
        short = make_run(data, 10.0)
        long = make_run(data, args.seconds)
        print(f"runs written in {time.perf_counter() - t0:.1f} s", flush=True)
        csv = {d: (d / "samples.csv").stat().st_size for d in (short, long)}
        ids = {d: int(d.name.split("-")[1]) for d in (short, long)}
        load = os.getloadavg()
        server = start_server(data, viser="false", slot_s="7200")
        rows: list[tuple[str, dict[str, Any]]] = []
        try:
            with sync_playwright() as pw:
                launcher = niced_chromium(tmp)
                browser = pw.chromium.launch(
                    executable_path=str(launcher), args=CHROMIUM_ARGS, headless=True
                )
                plan = [
                    ("10 s run, first open (sidecar built)", short),
                    (f"{args.seconds:g} s run, first open (sidecar built)", long),
                    ("10 s run, sidecar there", short),
                    (f"{args.seconds:g} s run, sidecar there", long),
                ]
                for name, d in plan:
                    r = replay_case(browser, server.url, ids[d], csv[d])
                    print(name, json.dumps(r), flush=True)
                    rows.append((name, r))
                browser.close()
        finally:
            server.stop()
        table = render(rows, args, load)
        print(table)
        if args.json:
            args.json.write_text(json.dumps(dict(rows), indent=1))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
