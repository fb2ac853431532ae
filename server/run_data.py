"""A recorded run read from its directory alone (``meta.json`` + ``samples.csv``).

Everything that exports, compares, plots or decimates a run starts here, so none of it depends
on the live loop: a run is a pure function of its folder (the layout is ``server.recorder``'s).

The CSV is read in chunks of whole lines (``iter_chunks``), never all at once unless asked
(``load``). A header may carry units (``hub_angle [rad]``) or not; a units row under a plain
header is skipped too, so a file from an older or newer recorder reads the same.
"""

from __future__ import annotations

import json
import os
import re
import threading
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from controlcore.signals import SampleSchema

from .recorder import (
    CHUNK_ROWS,
    META,
    SAMPLES,
    RunNotFound,
    is_numeric_row,
    iter_csv_lines,
    parse_rows,
    stack_rows,
)

__all__ = [
    "RunData",
    "open_run",
    "run_dir",
    "column_units",
    "parse_header",
    "CHUNK_ROWS",
    "SIDECAR",
    "column_store",
    "ensure_sidecar",
    "sidecar_paths",
]

FloatArray = npt.NDArray[np.float64]
_UNIT_IN_NAME = re.compile(r"^\s*([^\[\]]+?)\s*\[([^\[\]]*)\]\s*$")

# Units of the recorder's columns when controlcore.signals.SampleSchema is not there yet
# (SampleLayout's comments, in SI). Strains are dimensionless ("1"), mode is a code.
_FALLBACK_UNITS = {
    "t": "s",
    "hub_angle": "rad",
    "hub_rate": "rad/s",
    "tip_deflection": "m",
    "tip_angle": "rad",
    "root_moment": "N m",
    "torque": "N m",
    "torque_requested": "N m",
    "reference": "rad",
    "reference_rate": "rad/s",
    "mode": "1",
    "exec_time": "s",
    "period_error": "s",
}
_FALLBACK_PREFIX = {"strain_": "1", "q_": "m"}


def column_units(fields: Sequence[str]) -> dict[str, str]:
    """Unit of each column: from the sample schema where it knows the name, else SI defaults."""
    schema_unit = _schema_units(fields)
    out = {}
    for name in fields:
        unit = schema_unit.get(name)
        if unit is None:
            unit = _FALLBACK_UNITS.get(name)
        if unit is None:
            unit = next((u for p, u in _FALLBACK_PREFIX.items() if name.startswith(p)), "")
        out[name] = unit
    return out


def _schema_units(fields: Sequence[str]) -> dict[str, str]:
    """Units from controlcore.signals.SampleSchema for a header without units."""
    n_gauges = sum(1 for f in fields if f.startswith("strain_"))
    n_modal = sum(1 for f in fields if re.fullmatch(r"q_\d+", f))
    try:
        schema = SampleSchema(n_gauges=n_gauges, n_modal=n_modal)
        return {c.name: c.unit for c in schema.columns}
    except (TypeError, ValueError, AttributeError):
        return {}


def parse_header(line: str) -> tuple[list[str], dict[str, str]]:
    """Column names and the units written in them (``name [unit]``) of a CSV header line."""
    names, units = [], {}
    for cell in line.strip().split(","):
        m = _UNIT_IN_NAME.match(cell)
        name = m.group(1) if m else cell.strip()
        names.append(name)
        if m:
            units[name] = m.group(2)
    return names, units


def run_dir(data_dir: Path, run_id: int) -> Path:
    """The folder of run ``run_id`` under the recorder's data directory (RunNotFound if none)."""
    path = Path(data_dir) / f"run-{int(run_id):06d}"
    if not (path / META).is_file():
        raise RunNotFound(run_id)
    return path


@dataclass
class RunData:
    """One recorded run's files: metadata, columns, units, and chunked access to the rows."""

    path: Path
    meta: dict[str, Any]
    fields: list[str]
    units: dict[str, str]
    data_offset: int  # [bytes] where the first data row starts in samples.csv
    _index: dict[str, int] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        self._index = {name: k for k, name in enumerate(self.fields)}

    @property
    def run_id(self) -> int:
        return int(self.meta.get("id") or int(self.path.name.split("-")[-1]))

    @property
    def csv_path(self) -> Path:
        return self.path / SAMPLES

    @property
    def final(self) -> bool:
        """The CSV will not grow any more (the recorder closed it)."""
        return self.meta.get("status") != "recording"

    def col(self, name: str) -> int:
        """Column index of ``name`` (KeyError naming it and the columns there are)."""
        try:
            return self._index[name]
        except KeyError:
            raise KeyError(f"no column {name!r}; the run has {', '.join(self.fields)}") from None

    def iter_lines(self, rows: int = CHUNK_ROWS) -> Iterator[list[str]]:
        """The data rows as text, ``rows`` complete lines at a time (a half-written or
        malformed last line is left out, as the recorder's reader does)."""
        return iter_csv_lines(self.csv_path, self.data_offset, len(self.fields), rows)

    def iter_chunks(self, rows: int = CHUNK_ROWS) -> Iterator[FloatArray]:
        """The data rows as float64 arrays of shape (≤rows, n_columns)."""
        for lines in self.iter_lines(rows):
            yield parse_rows(lines, len(self.fields))

    def load(self) -> FloatArray:
        """All rows at once (short runs, metrics); shape (n_rows, n_columns)."""
        return stack_rows(list(self.iter_chunks()), len(self.fields))

    def columns(self, names: Sequence[str] | None = None) -> dict[str, FloatArray]:
        """Whole columns by name (through the binary sidecar: only these columns are read)."""
        store = column_store(self)
        return {n: np.asarray(store[self.col(n)]) for n in (names or self.fields)}

    # --- metadata views ------------------------------------------------------------------
    @property
    def controller(self) -> dict[str, Any]:
        return dict(self.meta.get("controller") or {})

    @property
    def reference(self) -> dict[str, Any]:
        return dict(self.meta.get("reference") or {})

    def label(self) -> str:
        """A legend label, e.g. ``run 3: joint_pd kp=1.5 kd=0.6``."""
        return f"run {self.run_id}: {controller_text(self.controller)}"

    def events_timeline(self, t: FloatArray | None = None) -> list[dict[str, Any]]:
        """Recorded events and supervisor transitions in time order, each with ``t_s``
        (seconds from the run's first row) when it can be placed, and ``wall_time``.

        Events carry the loop sequence number ``seq`` of the row they took effect at
        (row index = seq − start_seq); transitions carry the loop clock ``t``. ``t`` is the
        run's time column (loaded here from the sidecar when not given).
        """
        if t is None:
            t = self.columns(["t"])["t"] if "t" in self._index else np.empty(0)
        t0 = float(t[0]) if t.size else 0.0
        start_seq = self.meta.get("start_seq")
        started = self.meta.get("started_at")
        out: list[dict[str, Any]] = []
        for ev in self.meta.get("events") or []:
            item = {"kind": ev.get("kind", "event"), **ev}
            k = None
            if isinstance(ev.get("seq"), int | float) and isinstance(start_seq, int | float):
                k = int(ev["seq"]) - int(start_seq)
            if k is not None and t.size:
                item["t_s"] = float(t[min(max(k, 0), t.size - 1)] - t0)
            elif isinstance(ev.get("wall_time"), int | float) and isinstance(started, int | float):
                item["t_s"] = float(ev["wall_time"] - started)
            out.append(item)
        # Transitions carry the loop clock; the CSV's t is the loop clock less t0_s (when the
        # recorder shifts it to start at 0) or the loop clock itself (older runs).
        shift = float(self.meta.get("t0_s") or 0.0)
        for tr in self.meta.get("transitions") or []:
            item = {"kind": "transition", **tr}
            if isinstance(tr.get("t"), int | float) and t.size:
                item["t_s"] = float(tr["t"] - shift - t0)
            out.append(item)
        out.sort(key=lambda e: (e.get("t_s") is None, e.get("t_s") or 0.0))
        return out

    def gain_history(self, t: FloatArray | None = None) -> list[dict[str, Any]]:
        """The gains in force over the run: the initial set, then one entry per change."""
        history = [{"t_s": 0.0, "controller": self.controller.get("name"),
                    "gains": self.controller.get("gains") or {}}]  # fmt: skip
        for ev in self.events_timeline(t):
            if ev["kind"] in ("gains", "controller") and isinstance(ev.get("gains"), dict):
                history.append(
                    {
                        "t_s": ev.get("t_s"),
                        "controller": ev.get("name", history[-1]["controller"]),
                        "gains": ev["gains"],
                    }  # fmt: skip
                )
        return history


def controller_text(controller: dict[str, Any]) -> str:
    """``joint_pd kp=1.5 kd=0.6``: the gains in the order given, numbers shortened."""
    gains = controller.get("gains") or {}
    parts = [str(controller.get("name") or "?")]
    for k, v in gains.items():
        parts.append(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}")
    return " ".join(parts)


def open_run(path: Path) -> RunData:
    """Read a run directory's metadata and CSV header (not its rows)."""
    path = Path(path)
    try:
        meta = json.loads((path / META).read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise RunNotFound(path.name) from exc
    csv = path / SAMPLES
    with open(csv, "rb") as f:
        header = f.readline()
        offset = len(header)
        second = f.readline()
    names, units = parse_header(header.decode("utf-8"))
    if second.endswith(b"\n") and not is_numeric_row(second.decode("utf-8").strip()):
        # A units row under a plain header.
        cells = second.decode("utf-8").strip().split(",")
        if len(cells) == len(names):
            units.update({n: u.strip().strip("[]") for n, u in zip(names, cells, strict=True)})
            offset += len(second)
    all_units = column_units(names)
    all_units.update(units)
    return RunData(path, meta, names, all_units, offset)


# --- the binary column file (sidecar) of a finished run ----------------------------------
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
        try:
            k = _write_columns(run, tmp, width, n)
            if k < n:  # malformed lines were skipped: write again with the rows there are
                _write_columns(run, tmp, width, k)
            os.replace(tmp, out)
        except OSError:
            tmp.unlink(missing_ok=True)  # a full disk: give the blocks back
            raise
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
    try:
        path = ensure_sidecar(run)
    except OSError:  # a full or read-only disk takes no sidecar: parse the CSV instead
        path = None
    if path is None:
        return np.ascontiguousarray(run.load().T)
    return np.load(path, mmap_mode="r")


def sidecar_paths(run_dir: Path) -> list[Path]:
    """The files ``ensure_sidecar`` writes in a run directory (to clean up)."""
    return [Path(run_dir) / SIDECAR, Path(run_dir) / _SIDECAR_INFO]
