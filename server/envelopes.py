"""Decimated min/max envelopes of a recorded run, for overviews of long runs.

A 600 s run at 1 kHz is 600,000 rows (~130 MB of CSV). To draw it in ``px`` pixel columns the
server returns, per column, the min and max of the samples falling in each pixel's time slice:
a line drawn through (t, min)–(t, max) pairs looks exactly like the full trace. When the window
holds no more rows than two per pixel, the rows themselves are returned (a zoomed window at
full resolution).

The CSV is never loaded whole. The first request of a finished run converts it, in chunks of
``CHUNK_ROWS`` lines, into a column-major float64 sidecar ``samples.columns.npy`` beside it;
later requests memory-map that file and touch only the rows and columns they need (a window is
found by binary search on ``t``). A run still recording is streamed chunk by chunk instead.
"""

from __future__ import annotations

import json
import math
import os
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from .run_data import CHUNK_ROWS, RunData, open_run

__all__ = ["Envelope", "envelope", "ensure_sidecar", "column_store", "SIDECAR"]

FloatArray = npt.NDArray[np.float64]
SIDECAR = "samples.columns.npy"
_SIDECAR_INFO = "samples.columns.json"
_locks: dict[Path, threading.Lock] = {}
_locks_guard = threading.Lock()


def _lock_for(path: Path) -> threading.Lock:
    with _locks_guard:
        return _locks.setdefault(path.resolve(), threading.Lock())


def _csv_stamp(run: RunData) -> dict[str, Any]:
    st = run.csv_path.stat()
    return {"csv_size": st.st_size, "csv_mtime_ns": st.st_mtime_ns, "fields": run.fields}


def _count_lines(run: RunData) -> int:
    """Newlines after the header: the row count, or a bound when some line is malformed."""
    n = 0
    with open(run.csv_path, "rb") as f:
        f.seek(run.data_offset)
        while block := f.read(1 << 22):
            n += block.count(b"\n")
    return n


def _write_npy_header(f: Any, shape: tuple[int, int]) -> int:
    """An .npy header for a C-order float64 array of ``shape``; returns the data offset."""
    header = {"descr": "<f8", "fortran_order": False, "shape": shape}
    np.lib.format.write_array_header_2_0(f, header)
    return f.tell()


def ensure_sidecar(run: RunData | Path) -> Path | None:
    """Write (or reuse) the binary column file of a finished run; None while it records.

    Memory stays at one chunk: rows are counted first, then parsed ``CHUNK_ROWS`` at a time
    and each column's slice written at its place in the (n_columns, n_rows) file with plain
    positioned writes (a writable memory map would hold every page it dirtied resident).
    """
    if not isinstance(run, RunData):
        run = open_run(run)
    if not run.final:
        return None
    out = run.path / SIDECAR
    info = run.path / _SIDECAR_INFO
    with _lock_for(run.path):
        stamp = _csv_stamp(run)
        try:
            if out.is_file() and json.loads(info.read_text(encoding="utf-8")) == stamp:
                return out
        except (OSError, ValueError):
            pass
        n = _count_lines(run)
        width = len(run.fields)
        tmp = out.with_name(out.name + ".tmp")
        k = _write_columns(run, tmp, width, n)
        if k < n:  # malformed lines were skipped: write again with the rows there are
            _write_columns(run, tmp, width, k)
        os.replace(tmp, out)
        info.write_text(json.dumps(stamp), encoding="utf-8")
        return out


def _write_columns(run: RunData, path: Path, width: int, n: int) -> int:
    """Parse the CSV into ``path`` as a (width, n) float64 .npy; returns the rows parsed."""
    with open(path, "wb") as f:
        offset = _write_npy_header(f, (width, n))
        f.truncate(offset + width * n * 8)
        fd = f.fileno()
        k = 0
        for chunk in run.iter_chunks(CHUNK_ROWS):
            m = min(chunk.shape[0], n - k)
            cols = np.ascontiguousarray(chunk[:m].T)
            for j in range(width):
                os.pwrite(fd, cols[j].tobytes(), offset + (j * n + k) * 8)
            k += m
    return k


def column_store(run: RunData) -> FloatArray:
    """All columns, shape (n_columns, n_rows): a read-only memory map of the sidecar for a
    finished run, an in-memory array for one still recording."""
    path = ensure_sidecar(run)
    if path is None:
        return np.ascontiguousarray(run.load().T)
    return np.load(path, mmap_mode="r")


@dataclass
class Envelope:
    """Per-column traces of a time window. ``t`` [s] from the run's first row.

    ``decimated``: each entry of ``t`` is one pixel column's first sample time (``t_end`` its
    last), with ``min``/``max`` per signal; otherwise ``t`` are the rows and ``values`` hold the
    samples.
    """

    run_id: int
    t0_s: float
    t1_s: float
    px: int
    n_rows: int  # rows inside the window
    decimated: bool
    t: FloatArray
    t_end: FloatArray | None
    traces: dict[str, dict[str, FloatArray]]
    units: dict[str, str]
    t_origin_s: float  # loop-clock time of the run's first row
    duration_s: float  # of the whole run, first row to last

    def to_json(self) -> dict[str, Any]:
        def plain(a: FloatArray) -> list[float | None]:
            return [v if math.isfinite(v) else None for v in a.tolist()]

        return {
            "run_id": self.run_id,
            "t0_s": self.t0_s,
            "t1_s": self.t1_s,
            "px": self.px,
            "n_rows": self.n_rows,
            "decimated": self.decimated,
            "t": plain(self.t),
            "t_end": plain(self.t_end) if self.t_end is not None else None,
            "columns": {n: {k: plain(v) for k, v in tr.items()} for n, tr in self.traces.items()},
            "units": self.units,
            "t_origin_s": self.t_origin_s,
            "duration_s": self.duration_s,
        }


def envelope(
    run: RunData,
    columns: Sequence[str],
    *,
    t0_s: float | None = None,
    t1_s: float | None = None,
    px: int = 1000,
) -> Envelope:
    """Min/max per pixel column of ``columns`` over [t0_s, t1_s] (seconds from the run's first
    row; default the whole run), or the rows themselves when there are ≤ 2·px of them."""
    if px < 1:
        raise ValueError(f"px must be ≥ 1, got {px}")
    idx = [run.col(c) for c in columns]  # KeyError naming an unknown column
    store = column_store(run)
    t_all = store[run.col("t")]
    n_all = t_all.shape[0]
    origin = float(t_all[0]) if n_all else 0.0
    loop_origin = origin + float(run.meta.get("t0_s") or 0.0)  # the loop clock at row 0
    duration = float(t_all[-1] - origin) if n_all else 0.0
    lo = 0.0 if t0_s is None else float(t0_s)
    hi = max(duration, lo) if t1_s is None else float(t1_s)  # t0 past the end: an empty window
    if hi < lo:
        raise ValueError(f"t1 ({hi}) must not be before t0 ({lo})")
    # The window by binary search on the (monotonic) loop clock: only its rows are read.
    i0 = int(np.searchsorted(t_all, origin + lo, side="left"))
    i1 = int(np.searchsorted(t_all, origin + hi, side="right"))
    t = np.asarray(t_all[i0:i1], dtype=np.float64) - origin
    n = t.shape[0]
    units = {c: run.units.get(c, "") for c in ["t", *columns]}
    if n <= 2 * px:
        traces = {
            c: {"values": np.array(store[k, i0:i1])} for c, k in zip(columns, idx, strict=True)
        }
        return Envelope(
            run.run_id, lo, hi, px, n, False, t, None, traces, units, loop_origin, duration
        )
    width = (hi - lo) / px
    pixel = np.minimum(((t - lo) / width).astype(np.int64), px - 1)
    starts = np.flatnonzero(np.r_[True, pixel[1:] != pixel[:-1]])  # empty pixels are skipped
    ends = np.r_[starts[1:], n] - 1
    traces = {}
    for c, k in zip(columns, idx, strict=True):
        v = store[k, i0:i1]
        traces[c] = {
            "min": np.minimum.reduceat(v, starts),
            "max": np.maximum.reduceat(v, starts),
        }
    return Envelope(
        run.run_id, lo, hi, px, n, True, t[starts], t[ends], traces, units, loop_origin, duration
    )


def sidecar_paths(run_dir: Path) -> list[Path]:
    """The files ``ensure_sidecar`` writes in a run directory (to clean up)."""
    return [Path(run_dir) / SIDECAR, Path(run_dir) / _SIDECAR_INFO]
