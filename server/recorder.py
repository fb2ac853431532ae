"""Runs to disk, as they happen: one directory per run under the data directory.

    <data_dir>/run-000042/samples.csv   header: ``name [unit]`` per column of the sample schema
                                        (units SI; ``[1]`` = dimensionless: strain is m/m, so
                                        1e-6 is 1 µε); one row per loop cycle from the run's
                                        start to its stop (inclusive of the first cycle after
                                        it: the row that shows why); ``t`` starts at 0
    <data_dir>/run-000042/meta.json     controller, gains (and live changes), reference, model,
                                        backend, schema, software version, timing, faults,
                                        counters, metrics

The files are opened (:meth:`RunRecorder.open`) *before* the loop starts the run, so a data
directory that cannot take a run refuses it while the rig is still idle. Rows are appended and
flushed each time the lab's pump hands them over; the first write error ends the recording
(:class:`RecordingFailed`, raised once), so rows are never written twice. ``meta.json`` is
written when the run opens (``status: "recording"``) and replaced atomically when it ends
(``"finishing"`` while the metrics are computed, then its end state: ``"complete"``,
``"stopped"``, ``"faulted"`` or ``"estopped"``). Runs a
previous process left ``recording`` or ``finishing``, or whose metadata cannot be read, are
marked ``"interrupted"`` when the server starts again (listed, never hidden). Run ids keep
counting across restarts.

Counters in every closed run (the Runs panel shows them): ``cycles_executed`` (loop cycles the
run spanned, by sequence number), ``cycles_skipped`` (deadlines the loop skipped after
overruns, from ``t``), ``rows_recorded`` (rows in the CSV) and ``samples_lost`` (executed but
not recorded: overwritten in the ring before the pump read them, or after a write failure).

Numbers are written with Python's shortest round-trip ``repr``, so a CSV value parses back to
exactly the float the loop produced (and that the stream sent, less the run's ``t0_s``).
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import os
import re
import shutil
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from controlcore.analysis import json_ready as json_safe  # the one JSON sanitiser

__all__ = [
    "RunRecorder",
    "RunNotFound",
    "RecordingFailed",
    "load_csv",
    "iter_csv_lines",
    "parse_rows",
    "stack_rows",
    "is_numeric_row",
    "json_safe",
    "run_dir_name",
    "csv_filename",
    "column_name",
    "RUN_STATUSES",
    "END_STATES",
]

log = logging.getLogger("flexlab.recorder")

_RUN_DIR = re.compile(r"^run-(\d{6,})$")
META = "meta.json"
SAMPLES = "samples.csv"
#: How a closed run ended: its duration elapsed, the operator stopped it (or a new run or the
#: shutdown did), a fault (supervisor, loop died, recording failed), an e-stop.
END_STATES = ("complete", "stopped", "faulted", "estopped")
#: recording → finishing → an end state; interrupted when the server died mid-way.
RUN_STATUSES = ("recording", "finishing", *END_STATES, "interrupted")
#: Bytes one CSV row takes at most (25 columns of shortest-repr floats), for the disk budget.
ROW_BYTES_MAX = 600


def run_dir_name(run_id: int) -> str:
    """The folder of a run under the data directory (the one definition of the naming)."""
    return f"run-{run_id:06d}"


def csv_filename(run_id: int) -> str:
    """The file name a run's CSV is served (and should be saved) as."""
    return f"{run_dir_name(run_id)}.csv"


def column_name(header_cell: str) -> str:
    """``"hub_angle [rad]"`` → ``"hub_angle"`` (a plain name passes through)."""
    return header_cell.split(" [", 1)[0].strip()


class RunNotFound(KeyError):
    """No run with that id on disk."""


class RecordingFailed(OSError):
    """Writing the active run failed (disk full, read-only...); the recording has stopped."""


#: Rows per chunk when a CSV is read back: ~7 MB of text, 3 MB of float64 at 19 columns.
CHUNK_ROWS = 20_000
#: [B] read from a CSV at a time: one decode and split of it holds the GIL for about 1 ms.
READ_BYTES = 1 << 20
#: [B] of CSV text per ``numpy.loadtxt`` call (about 2 ms of parsing). One call holds the GIL
#: throughout, and the server's event loop (state, e-stop, the stream) waits that long: a
#: whole 60 s run in one call froze it for 250 ms, a 600 s run would for seconds
#: (bench/bench_run_close.py).
PARSE_BYTES = 1 << 16


def iter_csv_lines(
    path: Path, offset: int, width: int, rows: int, *, unterminated: bool = False
) -> Iterator[list[str]]:
    """The data lines of a CSV from byte ``offset``, ``rows`` lines at a time; a line without
    ``width`` fields is left out. An unterminated last line (a run still being written, or
    cut by a crash) is left out too, unless ``unterminated`` and it is all numbers."""
    with open(path, "rb") as f:
        f.seek(offset)
        rest = b""
        batch: list[str] = []
        while True:
            block = f.read(READ_BYTES)
            if not block:
                break
            block = rest + block
            cut = block.rfind(b"\n")
            if cut < 0:
                rest = block
                continue
            rest = block[cut + 1 :]
            for line in block[:cut].decode("utf-8").split("\n"):
                if line and line.count(",") == width - 1:
                    batch.append(line.rstrip("\r"))
                if len(batch) >= rows:
                    yield batch
                    batch = []
        tail = rest.decode("utf-8", "replace").rstrip("\r")
        if unterminated and tail.count(",") == width - 1 and is_numeric_row(tail):
            batch.append(tail)
        if batch:
            yield batch


def is_numeric_row(line: str) -> bool:
    """Every comma-separated field of ``line`` reads as a float."""
    try:
        [float(x) for x in line.split(",")]
    except ValueError:
        return False
    return True


def parse_rows(lines: Sequence[str], width: int) -> np.ndarray:
    """CSV lines as a float64 (n, width) array, about ``PARSE_BYTES`` of text per parse."""
    per = max(1, PARSE_BYTES // (len(lines[0]) + 1)) if lines else 1  # rows are alike in length
    pieces = [
        np.loadtxt(lines[k : k + per], delimiter=",", ndmin=2, dtype=np.float64)
        for k in range(0, len(lines), per)
    ]
    return stack_rows(pieces, width)


def stack_rows(pieces: Sequence[np.ndarray], width: int) -> np.ndarray:
    """Row blocks one under the other (no copy for a single block; none: a (0, width) array)."""
    if not pieces:
        return np.empty((0, width))
    return pieces[0] if len(pieces) == 1 else np.concatenate(pieces)


def load_csv(path: Path) -> tuple[list[str], np.ndarray]:
    """Column names (units stripped) and rows of a samples CSV (empty: a (0, n) array)."""
    with open(path, "rb") as f:
        first = f.readline()
    header = [column_name(c) for c in first.decode("utf-8").strip().split(",")]
    width = len(header)
    batches = iter_csv_lines(path, len(first), width, CHUNK_ROWS, unterminated=True)
    return header, stack_rows([parse_rows(b, width) for b in batches], width)


def _write_all(f: BinaryIO, data: bytes) -> None:
    """Write every byte to an unbuffered file (a raw write may take only part)."""
    view = memoryview(data)
    while view:
        n = f.write(view)
        if not n:
            raise OSError("write made no progress")
        view = view[n:]


#: [B] of trailing spaces kept in every ``meta.json`` (JSON ignores them): the run's final
#: metadata can then be written over the file in place when the disk is full, into blocks it
#: already has, so a run cut by a full disk still ends closed, with its counters, on disk.
META_SLACK = 32 * 1024


def _meta_bytes(data: dict[str, Any]) -> bytes:
    return json.dumps(json_safe(data), indent=2, allow_nan=False).encode("utf-8")


def _write_json_atomic(path: Path, data: dict[str, Any]) -> None:
    """Write ``path`` whole through a temporary file (never a half-written file)."""
    tmp = path.with_suffix(".json.tmp")
    try:
        with open(tmp, "wb") as f:
            _write_all(f, _meta_bytes(data) + b"\n" + b" " * META_SLACK)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError:
        with contextlib.suppress(OSError):
            tmp.unlink()  # a full disk: give its blocks back
        raise


def _write_json_in_place(path: Path, data: dict[str, Any]) -> None:
    """Overwrite ``path`` within its current length (padded with spaces): no new blocks.
    Raises OSError when the file is missing or the metadata no longer fits."""
    body = _meta_bytes(data) + b"\n"
    with open(path, "r+b") as f:
        size = os.fstat(f.fileno()).st_size
        if len(body) > size:
            raise OSError(errno.ENOSPC, f"metadata ({len(body)} B) exceeds its reserve ({size} B)")
        f.write(body + b" " * (size - len(body)))
        f.flush()
        os.fsync(f.fileno())


@dataclass
class _Active:
    """The run being written."""

    run_id: int
    path: Path
    meta: dict[str, Any]
    csv: BinaryIO  # unbuffered: what write() returned is on the file, nothing is pending
    good_bytes: int = 0  # the file's length after the last complete write
    next_seq: int | None = None  # None until the loop started the run
    rows: int = 0
    lost: int = 0
    t0: float | None = None
    t_last: float | None = None
    failed: str | None = None


class RunRecorder:
    """Writes runs under ``data_dir`` and answers questions about stored runs. Thread-safe.

    ``columns``: (name, unit) of each sample column, in row order; ``schema``: the sample
    schema's JSON, stored in every run's metadata.
    """

    def __init__(
        self,
        data_dir: Path,
        columns: Sequence[tuple[str, str]],
        *,
        schema: dict[str, Any] | None = None,
        rate_hz: float = 1000.0,
        on_closed: Callable[[Path], object] | None = None,
    ) -> None:
        self.data_dir = Path(data_dir)
        # Called with the run's folder once its metadata is final, in the closing worker
        # thread (the server builds the run's binary column file there, so the first replay
        # or envelope of a long run does not wait for a parse of its CSV).
        self._on_closed = on_closed
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.fields = [name for name, _ in columns]
        self._header = ",".join(f"{name} [{unit}]" for name, unit in columns) + "\n"
        self._t_col = self.fields.index("t")
        self.schema = schema
        self.rate_hz = float(rate_hz)
        self._lock = threading.RLock()
        self._active: _Active | None = None
        self._finishers: list[threading.Thread] = []
        # Metadata that could not be written (disk full): served from memory until restart.
        self._unsaved: dict[int, dict[str, Any]] = {}
        self._next_id = 1 + max(self._ids(), default=0)
        self._recover()

    # --- stored runs ---------------------------------------------------------------------
    def _ids(self) -> list[int]:
        ids = []
        for entry in self.data_dir.iterdir():
            m = _RUN_DIR.match(entry.name)
            if m and entry.is_dir():
                ids.append(int(m.group(1)))
        return sorted(ids)

    def _dir(self, run_id: int) -> Path:
        return self.data_dir / run_dir_name(run_id)

    def _save(self, run_id: int, meta: dict[str, Any]) -> None:
        """Write a run's metadata; if the disk refuses, keep it in memory (and say so)."""
        path = self._dir(run_id) / META
        try:
            _write_json_atomic(path, meta)
        except OSError as exc:
            try:  # the disk is full: over the old file, in the blocks it already holds
                _write_json_in_place(path, meta)
            except OSError:
                if run_id not in self._unsaved:
                    log.error("run %s: metadata not written: %s", run_id, exc)
                self._unsaved[run_id] = {**meta, "meta_write_error": str(exc)}
                return
            log.warning("run %s: metadata written in place (%s)", run_id, exc.strerror or exc)
        self._unsaved.pop(run_id, None)

    def _recover(self) -> None:
        """Mark runs a previous process left unfinished (or unreadable) as interrupted."""
        for run_id in self._ids():
            path = self._dir(run_id)
            try:
                meta = json.loads((path / META).read_text(encoding="utf-8"))
                if not isinstance(meta, dict):
                    raise ValueError("not a JSON object")
            except (OSError, ValueError) as exc:
                meta = {
                    "id": run_id,
                    "status": "recording",
                    "started_at": path.stat().st_mtime,
                    "end_reason": f"metadata unreadable ({type(exc).__name__})",
                }
            if meta.get("status") not in ("recording", "finishing"):
                continue  # closed: its ending is never rewritten
            if meta.get("status") == "finishing" and meta.get("final_status") in END_STATES:
                # Closed (counters, end reason) but stopped while its metrics were computed:
                # it keeps the ending it had; only the metrics are missing.
                meta["status"] = meta.pop("final_status")
                meta.setdefault("metrics", {"error": "the server stopped before they were written"})
                self._save(run_id, meta)
                continue
            n = 0
            try:
                n = load_csv(path / SAMPLES)[1].shape[0]
            except (OSError, ValueError):
                pass
            meta.setdefault("end_reason", "server stopped while recording")
            meta.update(status="interrupted", n_samples=n, rows_recorded=n)
            self._save(run_id, meta)

    def list_runs(self) -> list[dict[str, Any]]:
        """Metadata of every stored run, oldest first."""
        out = []
        for run_id in self._ids():
            try:
                out.append(self.get(run_id))
            except RunNotFound:
                continue
        return out

    def get(self, run_id: int) -> dict[str, Any]:
        """Metadata of one run (live counters for the run being recorded)."""
        with self._lock:
            active = self._active
            if active is not None and active.run_id == run_id:
                return {**active.meta, "n_samples": active.rows, "rows_recorded": active.rows}
            if run_id in self._unsaved:
                return dict(self._unsaved[run_id])
        try:
            meta = json.loads((self._dir(run_id) / META).read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise RunNotFound(run_id) from exc
        if not isinstance(meta, dict):
            raise RunNotFound(run_id)
        return meta

    def csv_path(self, run_id: int) -> Path:
        """The samples file of a run (may still be growing)."""
        self.get(run_id)
        return self._dir(run_id) / SAMPLES

    def used_bytes(self) -> int:
        """Bytes the stored runs take on disk."""
        total = 0
        for root, _, files in os.walk(self.data_dir):
            for name in files:
                try:
                    total += os.path.getsize(os.path.join(root, name))
                except OSError:
                    pass
        return total

    def free_bytes(self) -> int:
        return shutil.disk_usage(self.data_dir).free

    @property
    def last_id(self) -> int | None:
        """The newest stored run's id."""
        ids = self._ids()
        return ids[-1] if ids else None

    @property
    def active_id(self) -> int | None:
        a = self._active
        return a.run_id if a is not None else None

    @property
    def active_next_seq(self) -> int | None:
        """The next loop sequence number the active run wants (None: none, or not started)."""
        a = self._active
        return a.next_seq if a is not None and a.failed is None else None

    @property
    def active_error(self) -> str | None:
        a = self._active
        return a.failed if a is not None else None

    # --- recording -----------------------------------------------------------------------
    def open(self, meta: dict[str, Any]) -> int:
        """Create the run's folder, CSV header and metadata; raises OSError if the disk
        refuses (nothing is left behind then). Returns the run id."""
        with self._lock:
            if self._active is not None:
                raise RuntimeError("a run is already being recorded")
            run_id = self._next_id
            path = self._dir(run_id)
            meta = {
                "id": run_id,
                "status": "recording",
                "started_at": time.time(),
                "ended_at": None,
                "fields": self.fields,
                "schema": self.schema,
                "csv_filename": csv_filename(run_id),
                "events": [],
                **meta,
            }
            try:
                path.mkdir(parents=True, exist_ok=False)
                csv = open(path / SAMPLES, "wb", buffering=0)  # noqa: SIM115
                try:
                    header = self._header.encode()
                    _write_all(csv, header)
                    os.fsync(csv.fileno())
                    _write_json_atomic(path / META, meta)
                except OSError:
                    csv.close()
                    raise
            except OSError:
                shutil.rmtree(path, ignore_errors=True)
                raise
            self._next_id += 1
            self._active = _Active(run_id, path, meta, csv, good_bytes=len(header))
            return run_id

    def started(self, start_seq: int, **meta: Any) -> None:
        """The loop started the open run at sequence number ``start_seq``."""
        with self._lock:
            a = self._active
            if a is None:
                return
            a.next_seq = int(start_seq)
            a.meta.update(start_seq=int(start_seq), **json_safe(meta))

    def discard(self) -> None:
        """Forget the open run the loop refused to start (its folder is removed)."""
        with self._lock:
            a, self._active = self._active, None
        if a is not None:
            a.csv.close()
            shutil.rmtree(a.path, ignore_errors=True)

    def append(self, rows: np.ndarray, first_seq: int) -> None:
        """Add consecutive rows starting at loop sequence number ``first_seq``.

        Raises :class:`RecordingFailed` on the first write error; later calls do nothing.
        """
        with self._lock:
            a = self._active
            if a is None or a.next_seq is None or a.failed is not None or rows.shape[0] == 0:
                return
            if first_seq > a.next_seq:
                a.lost += first_seq - a.next_seq
            elif first_seq < a.next_seq:  # overlap: keep only the new rows
                rows = rows[a.next_seq - first_seq :]
                first_seq = a.next_seq
                if rows.shape[0] == 0:
                    return
            if a.t0 is None:  # stored at once: an interrupted run keeps its time origin
                a.t0 = float(rows[0, self._t_col])
                a.meta["t0_s"] = a.t0
                self._save(a.run_id, a.meta)
            out = rows.copy()
            out[:, self._t_col] -= a.t0
            data = "".join(",".join(map(repr, r)) + "\n" for r in out.tolist()).encode()
            # The cursor moves first: a failed write is never retried (no duplicate rows).
            a.next_seq = first_seq + rows.shape[0]
            a.t_last = float(rows[-1, self._t_col])
            try:
                _write_all(a.csv, data)
            except OSError as exc:
                try:  # drop the part of the batch that made it: the file ends on a whole row
                    os.ftruncate(a.csv.fileno(), a.good_bytes)
                except OSError:
                    pass
                a.failed = f"recording stopped: {exc.strerror or exc}"
                a.meta["recording_error"] = a.failed
                log.error("run %s: %s", a.run_id, a.failed)
                raise RecordingFailed(a.failed) from exc
            a.good_bytes += len(data)
            a.rows += rows.shape[0]

    def event(self, kind: str, **data: Any) -> None:
        """Note something that happened during the run (e.g. a live gain change)."""
        with self._lock:
            if self._active is not None:
                self._active.meta["events"].append(
                    {"kind": kind, "wall_time": time.time(), **json_safe(data)}
                )

    def finish(
        self,
        final: dict[str, Any],
        *,
        end_state: str = "complete",
        metrics: Callable[[list[str], np.ndarray, dict[str, Any]], dict[str, Any]] | None = None,
        wait: bool = False,
    ) -> int | None:
        """Close the run: the CSV now, the metadata (with metrics) in a short worker thread.

        ``final`` is merged into the metadata (end_seq, end_reason, timing, transitions...);
        ``end_state``: the status the run gets once its metrics are written (one of
        ``END_STATES``); a write failure makes it ``faulted``.
        """
        if end_state not in END_STATES:
            raise ValueError(f"end_state must be one of {END_STATES}")
        with self._lock:
            a = self._active
            if a is None:
                return None
            self._active = None
            try:
                os.fsync(a.csv.fileno())
            except OSError as exc:
                a.failed = a.failed or f"recording stopped: {exc.strerror or exc}"
            finally:
                try:
                    a.csv.close()
                except OSError:
                    pass
            a.meta.update(json_safe(final))
            executed = self._executed(a, final.get("end_seq"))
            skipped = 0
            if a.t0 is not None and a.t_last is not None:
                spanned = round((a.t_last - a.t0) * self.rate_hz) + 1
                skipped = max(0, spanned - (a.rows + a.lost))
            a.meta.update(
                ended_at=time.time(),
                n_samples=a.rows,
                lost_samples=executed - a.rows,
                cycles_executed=executed,
                cycles_skipped=skipped,
                rows_recorded=a.rows,
                samples_lost=executed - a.rows,
                status="finishing",
                final_status="faulted" if a.failed else end_state,
            )
            if a.failed:
                a.meta["recording_error"] = a.failed
            self._save(a.run_id, a.meta)
        worker = threading.Thread(
            target=self._finalise,
            args=(a, metrics),
            name=f"flexlab-run-{a.run_id}",
            daemon=True,
        )
        self._finishers = [t for t in self._finishers if t.is_alive()] + [worker]
        worker.start()
        if wait:
            worker.join()
        return a.run_id

    @staticmethod
    def _executed(a: _Active, end_seq: int | None) -> int:
        """Loop cycles the run spanned: start_seq .. end_seq (the first row after it)."""
        start = a.meta.get("start_seq")
        if start is None:
            return a.rows
        if end_seq is not None:
            return max(a.rows, int(end_seq) + 1 - int(start))
        seen = (a.next_seq if a.next_seq is not None else int(start)) - int(start)
        return max(a.rows + a.lost, seen)

    def _finalise(
        self,
        a: _Active,
        metrics: Callable[[list[str], np.ndarray, dict[str, Any]], dict[str, Any]] | None,
    ) -> None:
        if metrics is not None:
            try:
                fields, data = load_csv(a.path / SAMPLES)
                a.meta["metrics"] = metrics(fields, data, a.meta.get("reference") or {})
            except Exception as exc:  # noqa: BLE001 - metrics are a bonus, the run is on disk
                log.warning("metrics of run %s failed: %s", a.run_id, exc)
                a.meta["metrics"] = {"error": f"{type(exc).__name__}: {exc}"}
        a.meta["status"] = a.meta.pop("final_status", "complete")
        with self._lock:
            self._save(a.run_id, a.meta)
        if self._on_closed is not None:
            try:
                self._on_closed(a.path)
            except Exception as exc:  # noqa: BLE001 - a bonus too (disk full): built on demand
                log.warning("after closing run %s: %s", a.run_id, exc)

    def join(self, timeout: float | None = 5.0) -> None:
        """Wait for metadata writers still finishing (at shutdown)."""
        for t in list(self._finishers):
            t.join(timeout)
