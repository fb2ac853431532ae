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

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from .run_data import (
    SIDECAR,
    RunData,
    column_store,
    ensure_sidecar,
    sidecar_paths,
)

# ensure_sidecar, column_store, SIDECAR and sidecar_paths live in server.run_data (reading a
# run); they are re-exported here, where envelope users have always found them.
__all__ = ["Envelope", "envelope", "ensure_sidecar", "column_store", "SIDECAR", "sidecar_paths"]

FloatArray = npt.NDArray[np.float64]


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
