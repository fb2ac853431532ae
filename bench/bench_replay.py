"""Long recorded runs (issue 17): time to the first envelope of a 600 s run and its memory.

A synthetic 600 s × 1 kHz run (600,000 rows of the sample schema's 19 columns, written by the
recorder class itself: header with units, shortest-repr floats) is decimated to a 1000-pixel
min/max envelope of five columns, the overview the console draws first. Against it, the
obvious way: ``numpy.loadtxt`` of the whole CSV, then the same min/max.

Rows (each in a fresh Python process, so one case's memory cannot hide in another's):

- numpy: ``np.loadtxt`` of the whole CSV + min/max per pixel (the reference);
- cold: ``server.envelopes.envelope`` on a run never served before (it converts the CSV in
  20,000-row chunks into the column sidecar, then decimates from the memory map);
- warm: the same request again (sidecar there: memory map + binary search + reduceat);
- zoom: a 1 s window at full resolution (1001 rows) from the warm sidecar;
- the JSON the endpoint sends for the warm overview (to_json + json.dumps).

Time: best of ``--repeat`` runs without tracing. Memory: ``tracemalloc`` peak of the measured
step (Python and numpy heap; pages of a memory-mapped file are page cache, not heap, and are
not counted) and the process's resident high-water mark minus its resident size before the
step (counts mapped pages it touched).

Run:  .venv/bin/python bench/bench_replay.py [--seconds 600] [--repeat 3] [--exports] [--write]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

COLUMNS = ["hub_angle", "tip_angle", "tip_deflection", "torque", "reference"]
PX = 1000


def make_run(data_dir: Path, seconds: float, rate_hz: float = 1000.0) -> Path:
    """Write a synthetic run with the recorder (block by block, as the lab's pump does)."""
    from controlcore.signals import SampleSchema
    from server.recorder import RunRecorder

    schema = SampleSchema()
    cols = [(c.name, c.unit) for c in schema.columns]
    try:
        rec = RunRecorder(data_dir, cols, schema=schema.to_json(), rate_hz=rate_hz)
    except TypeError:  # the recorder that took plain field names
        rec = RunRecorder(data_dir, [n for n, _ in cols])
    meta = {
        "operator": "bench",
        "controller": {"name": "joint_pd", "gains": {"kp": 3.0, "kd": 0.7}},
        "reference": {"kind": "square", "amplitude": 0.3, "frequency_hz": 0.1},
        "rate_hz": rate_hz,
    }
    if hasattr(rec, "open"):
        run_id = rec.open(meta)
        rec.started(0)
    else:
        run_id = rec.start({**meta, "start_seq": 0})
    n = int(round(seconds * rate_hz))
    rng = np.random.default_rng(0)
    block = 10_000
    for k0 in range(0, n, block):
        k = np.arange(k0, min(n, k0 + block))
        t = k / rate_hz
        rows = np.empty((k.size, schema.width))
        ref = 0.3 * np.sign(np.sin(2 * np.pi * 0.1 * t))
        for j in range(schema.width):  # smooth signals with noise: full-length float reprs
            wave = 0.1 * np.sin(2 * np.pi * (j + 1) * 0.05 * t)
            rows[:, j] = wave + 1e-3 * rng.standard_normal(k.size)
        rows[:, schema.index["t"]] = t
        rows[:, schema.index["reference"]] = ref
        rows[:, schema.index["mode"]] = 1.0
        rec.append(rows, int(k0))
    rec.finish({"end_seq": n - 1, "end_reason": "run complete"}, wait=True)
    return data_dir / f"run-{run_id:06d}"


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def _case(name: str, run_dir: Path) -> Any:
    """The step one row measures; returns something to keep alive until measured."""
    from server.envelopes import envelope, sidecar_paths
    from server.run_data import open_run

    if name == "numpy":
        data = np.loadtxt(run_dir / "samples.csv", delimiter=",", skiprows=1)
        t = data[:, 0] - data[0, 0]
        pixel = np.minimum((t / (t[-1] / PX)).astype(np.int64), PX - 1)
        starts = np.flatnonzero(np.r_[True, pixel[1:] != pixel[:-1]])
        names = open_run(run_dir).fields
        out = {}
        for c in COLUMNS:
            v = data[:, names.index(c)]
            out[c] = (np.minimum.reduceat(v, starts), np.maximum.reduceat(v, starts))
        return out
    if name == "cold":
        for p in sidecar_paths(run_dir):
            p.unlink(missing_ok=True)
        return envelope(open_run(run_dir), COLUMNS, px=PX)
    if name == "warm":
        return envelope(open_run(run_dir), COLUMNS, px=PX)
    if name == "zoom":
        return envelope(open_run(run_dir), COLUMNS, t0_s=300.0, t1_s=301.0, px=PX)
    if name == "json":
        return json.dumps(envelope(open_run(run_dir), COLUMNS, px=PX).to_json())
    if name in ("mcap", "mat", "csv"):
        from server.exports import write_export

        out = Path(tempfile.mkdtemp()) / f"x.{name}"
        write_export(run_dir, name, out)  # type: ignore[arg-type]
        size = out.stat().st_size
        shutil.rmtree(out.parent)
        return size
    raise ValueError(name)


def child(name: str, run_dir: Path, mode: str) -> None:
    """One measurement in this (fresh) process; prints a JSON line."""
    # Imports (controlcore for the units, scipy.io, mcap) are not the step measured.
    import mcap.writer  # noqa: F401
    import scipy.io  # noqa: F401

    import server.envelopes
    import server.exports  # noqa: F401
    from server.run_data import open_run

    open_run(run_dir)

    if name == "warm" or name == "zoom" or name == "json":
        server.envelopes.ensure_sidecar(run_dir)
    result: dict[str, Any] = {"case": name}
    if mode == "time":
        t0 = time.perf_counter()
        out = _case(name, run_dir)
        result["seconds"] = time.perf_counter() - t0
    else:
        import tracemalloc

        before = _rss_bytes()
        tracemalloc.start()
        out = _case(name, run_dir)
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        high = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        result["traced_peak_bytes"] = peak
        result["rss_growth_bytes"] = max(0, high - before)
    if isinstance(out, str):
        result["json_bytes"] = len(out)
    if isinstance(out, int):
        result["file_bytes"] = out
    print(json.dumps(result))


def measure(name: str, run_dir: Path, mode: str) -> dict[str, Any]:
    cmd = [sys.executable, __file__, "--child", name, "--run", str(run_dir), "--mode", mode]
    out = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    if out.returncode != 0:
        raise RuntimeError(f"{name} ({mode}) failed: {out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=600.0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--exports", action="store_true", help="also time MCAP/MAT/CSV exports")
    ap.add_argument("--write", action="store_true", help="append the table to bench/RESULTS.md")
    ap.add_argument("--child")
    ap.add_argument("--run")
    ap.add_argument("--mode", default="time")
    args = ap.parse_args()
    if args.child:
        child(args.child, Path(args.run), args.mode)
        return
    tmp = Path(tempfile.mkdtemp(prefix="bench_replay_"))
    try:
        t0 = time.perf_counter()
        run_dir = make_run(tmp, args.seconds)
        gen_s = time.perf_counter() - t0
        csv_bytes = (run_dir / "samples.csv").stat().st_size
        n_rows = sum(1 for _ in open(run_dir / "samples.csv")) - 1
        print(f"run: {n_rows} rows, {csv_bytes / 1e6:.1f} MB CSV, written in {gen_s:.1f} s")
        cases = ["numpy", "cold", "warm", "zoom", "json"]
        if args.exports:
            cases += ["csv", "mcap", "mat"]
        rows: dict[str, dict[str, Any]] = {}
        for name in cases:
            reps = args.repeat if name not in ("csv", "mcap", "mat") else 1
            times = [measure(name, run_dir, "time") for _ in range(reps)]
            mem = measure(name, run_dir, "memory")
            rows[name] = {**mem, **times[0], "seconds": min(r["seconds"] for r in times)}
            print(name, json.dumps(rows[name]))
        table = render(rows, n_rows, csv_bytes, args)
        print(table)
        if args.write:
            with open(ROOT / "bench" / "RESULTS.md", "a", encoding="utf-8") as f:
                f.write("\n" + table)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def render(rows: dict[str, dict[str, Any]], n_rows: int, csv_bytes: int, args: Any) -> str:
    base = rows["numpy"]
    labels = {
        "numpy": "numpy.loadtxt whole CSV + min/max (reference)",
        "cold": "envelope, first request (CSV → sidecar in chunks)",
        "warm": "envelope, sidecar there",
        "zoom": "1 s window, full resolution (1001 rows)",
        "json": "warm envelope + its JSON",
        "csv": "export CSV with units",
        "mcap": "export MCAP",
        "mat": "export MAT v5",
    }
    load = os.getloadavg()[0]
    lines = [
        "## Replay of long runs",
        "",
        f"A synthetic {args.seconds:.0f} s × 1 kHz run ({n_rows:,} rows, 19 columns, "
        f"{csv_bytes / 1e6:.0f} MB CSV written by the recorder), a {PX}-pixel min/max envelope "
        f"of {len(COLUMNS)} columns. Each row in a fresh process; time = best of "
        f"{args.repeat}; memory = tracemalloc peak of the step (heap) and resident high-water "
        "growth (counts touched pages of the memory-mapped sidecar too). Python "
        f"{platform.python_version()}, numpy {np.__version__}, {platform.machine()}, "
        f"load average {load:.1f}, {time.strftime('%Y-%m-%d')}. `bench/bench_replay.py`.",
        "",
        "| step | time [s] | vs numpy | heap peak [MB] | vs numpy | RSS growth [MB] | output |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, r in rows.items():
        out = ""
        if "json_bytes" in r:
            out = f"{r['json_bytes'] / 1e3:.0f} kB JSON"
        if "file_bytes" in r:
            out = f"{r['file_bytes'] / 1e6:.0f} MB file"
        lines.append(
            f"| {labels[name]} | {r['seconds']:.3f} | {r['seconds'] / base['seconds']:.3f} | "
            f"{r['traced_peak_bytes'] / 1e6:.1f} | "
            f"{r['traced_peak_bytes'] / base['traced_peak_bytes']:.3f} | "
            f"{r['rss_growth_bytes'] / 1e6:.1f} | {out} |"
        )
    lines.append("")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
