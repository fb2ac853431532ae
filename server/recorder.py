"""Runs to disk, as they happen: one directory per run under the data directory.

    <data_dir>/run-000042/samples.csv   header = the sample layout's column names, one row per
                                        loop cycle from the run's start to its stop (inclusive
                                        of the first cycle after it: the row that shows why)
    <data_dir>/run-000042/meta.json     controller, gains (and live changes), reference, model
                                        parameters, backend, software version, timing, faults,
                                        metrics

Rows are appended and flushed each time the lab's pump hands them over, so a crash loses at
most the last fraction of a second; ``meta.json`` is written when the run starts
(``status: "recording"``) and replaced atomically when it ends (``"complete"``). A run found
still ``"recording"`` when the server starts again is marked ``"interrupted"`` with the rows
that reached the disk. Run ids keep counting across restarts.

Numbers are written with Python's shortest round-trip ``repr``, so a CSV value parses back to
exactly the float the loop produced (and that the stream sent).
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TextIO

import numpy as np

__all__ = ["RunRecorder", "RunNotFound", "run_metrics", "load_csv", "json_safe"]

log = logging.getLogger("flexlab.recorder")

_RUN_DIR = re.compile(r"^run-(\d{6,})$")
META = "meta.json"
SAMPLES = "samples.csv"


class RunNotFound(KeyError):
    """No run with that id on disk."""


def json_safe(value: Any) -> Any:
    """A JSON-ready copy: numpy scalars made plain, non-finite floats → None."""
    if isinstance(value, bool | int | str) or value is None:
        return value
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        v = float(value)
        return v if math.isfinite(v) else None
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple | np.ndarray):
        return [json_safe(v) for v in value]
    return str(value)


def load_csv(path: Path) -> tuple[list[str], np.ndarray]:
    """Header and rows of a samples CSV (an empty file gives a (0, n) array)."""
    with open(path, encoding="utf-8") as f:
        header = f.readline().strip().split(",")
        text = f.read()
    if not text.strip():
        return header, np.empty((0, len(header)))
    lines = text.splitlines()
    if lines and lines[-1].count(",") != len(header) - 1:  # a half-written last line
        lines = lines[:-1]
    if not lines:
        return header, np.empty((0, len(header)))
    data = np.loadtxt(lines, delimiter=",", ndmin=2)
    return header, data


def run_metrics(
    fields: Sequence[str], data: np.ndarray, reference: dict[str, Any]
) -> dict[str, Any]:
    """Metrics of a recorded run (via ``controlcore.analysis`` when it is there).

    Always: sample count, duration, peak torque, peak tip deflection, RMS tracking error of the
    hub angle, loop timing over the run. Step references add the step metrics of the hub and
    tip angles; sine/square references add tracking metrics at the reference frequency.
    """
    idx = {name: k for k, name in enumerate(fields)}
    out: dict[str, Any] = {"n_samples": int(data.shape[0])}
    if data.shape[0] < 2:
        return out
    running = data[:, idx["mode"]] == 1 if "mode" in idx else np.ones(data.shape[0], bool)
    if running.sum() >= 2:
        data = data[running]
    col = {name: data[:, k] for name, k in idx.items()}
    t = col["t"] - col["t"][0]
    out["duration_s"] = float(t[-1] + (t[1] - t[0]))
    out["peak_torque_nm"] = float(np.max(np.abs(col["torque"])))
    out["peak_tip_deflection_m"] = float(np.max(np.abs(col["tip_deflection"])))
    err = col["reference"] - col["hub_angle"]
    out["rms_tracking_error_rad"] = float(np.sqrt(np.mean(err**2)))
    out["final_hub_angle_rad"] = float(col["hub_angle"][-1])
    out["final_tip_angle_rad"] = float(col["tip_angle"][-1])
    if "period_error" in col:
        pe = np.abs(col["period_error"])
        out["timing"] = {
            "period_error_p50_s": float(np.percentile(pe, 50)),
            "period_error_p99_s": float(np.percentile(pe, 99)),
            "period_error_max_s": float(pe.max()),
            "exec_time_p50_s": float(np.percentile(col["exec_time"], 50)),
            "exec_time_p99_s": float(np.percentile(col["exec_time"], 99)),
        }
    try:
        from controlcore import analysis
    except ImportError:  # pragma: no cover - analysis ships with controlcore
        return json_safe(out)
    kind = reference.get("kind")
    try:
        if kind == "step":
            target = float(reference.get("offset", 0.0)) + float(reference["amplitude"])
            start = float(reference.get("start", 0.0))
            initial = float(reference.get("offset", 0.0))
            if target != initial:
                for name in ("hub_angle", "tip_angle"):
                    m = analysis.step_metrics(
                        t, col[name], target, initial=initial, t_step=start,
                        torque=col["torque"], tip_deflection=col["tip_deflection"],
                    )  # fmt: skip
                    out[f"step_{name}"] = m.to_dict()
        elif kind in ("sine", "square") and "frequency_hz" in reference:
            start = float(reference.get("start", 0.0))
            m = analysis.tracking_metrics(
                t, col["reference"], col["hub_angle"],
                frequency_hz=float(reference["frequency_hz"]), t_from=start,
            )  # fmt: skip
            out["tracking_hub_angle"] = m.to_dict()
    except (ValueError, KeyError, TypeError, FloatingPointError) as exc:
        out["metrics_error"] = str(exc)
    return json_safe(out)


def _write_json_atomic(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_suffix(".json.tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(json_safe(data), f, indent=2, allow_nan=False)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class _Active:
    """The run being written."""

    def __init__(self, run_id: int, path: Path, meta: dict[str, Any], csv: TextIO) -> None:
        self.run_id = run_id
        self.path = path
        self.meta = meta
        self.csv = csv
        self.n_rows = 0
        self.next_seq = int(meta["start_seq"])
        self.lost = 0


class RunRecorder:
    """Writes runs under ``data_dir`` and answers questions about stored runs. Thread-safe."""

    def __init__(self, data_dir: Path, fields: Sequence[str]) -> None:
        self.data_dir = Path(data_dir)
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.fields = list(fields)
        self._lock = threading.RLock()
        self._active: _Active | None = None
        self._next_id = 1 + max(self._ids(), default=0)
        self._finishers: list[threading.Thread] = []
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
        return self.data_dir / f"run-{run_id:06d}"

    def _recover(self) -> None:
        """Mark runs a previous process left half-written as interrupted."""
        for run_id in self._ids():
            path = self._dir(run_id)
            try:
                meta = json.loads((path / META).read_text(encoding="utf-8"))
            except (OSError, ValueError):
                continue
            if meta.get("status") != "recording":
                continue
            n = 0
            try:
                with open(path / SAMPLES, encoding="utf-8") as f:
                    n = max(0, sum(1 for _ in f) - 1)
            except OSError:
                pass
            meta.update(status="interrupted", n_samples=n, end_reason="server stopped")
            _write_json_atomic(path / META, meta)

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
                return {**active.meta, "n_samples": active.n_rows}
        try:
            return json.loads((self._dir(run_id) / META).read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise RunNotFound(run_id) from exc

    def csv_path(self, run_id: int) -> Path:
        """The samples file of a run (may still be growing)."""
        self.get(run_id)
        return self._dir(run_id) / SAMPLES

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
        a = self._active
        return a.next_seq if a is not None else None

    # --- recording -----------------------------------------------------------------------
    def start(self, meta: dict[str, Any]) -> int:
        """Open a new run; ``meta`` must hold ``start_seq``. Returns the run id."""
        with self._lock:
            if self._active is not None:
                raise RuntimeError("a run is already being recorded")
            run_id = self._next_id
            self._next_id += 1
            path = self._dir(run_id)
            path.mkdir(parents=True, exist_ok=False)
            meta = {
                "id": run_id,
                "status": "recording",
                "started_at": time.time(),
                "ended_at": None,
                "fields": self.fields,
                "events": [],
                **meta,
            }
            csv = open(path / SAMPLES, "w", encoding="utf-8", newline="")  # noqa: SIM115
            csv.write(",".join(self.fields) + "\n")
            csv.flush()
            _write_json_atomic(path / META, meta)
            self._active = _Active(run_id, path, meta, csv)
            return run_id

    def append(self, rows: np.ndarray, first_seq: int) -> None:
        """Add consecutive rows starting at loop sequence number ``first_seq``."""
        with self._lock:
            a = self._active
            if a is None or rows.shape[0] == 0:
                return
            if first_seq > a.next_seq:
                a.lost += first_seq - a.next_seq
            elif first_seq < a.next_seq:  # overlap: keep only the new rows
                rows = rows[a.next_seq - first_seq :]
                first_seq = a.next_seq
                if rows.shape[0] == 0:
                    return
            a.csv.write("".join(",".join(map(repr, r)) + "\n" for r in rows.tolist()))
            a.csv.flush()
            a.n_rows += rows.shape[0]
            a.next_seq = first_seq + rows.shape[0]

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
        on_done: Callable[[int], None] | None = None,
        wait: bool = False,
    ) -> int | None:
        """Close the run: the CSV now, the metadata (with metrics) in a short worker thread.

        ``final`` is merged into the metadata (end_seq, reason, timing, transitions...).
        """
        with self._lock:
            a = self._active
            if a is None:
                return None
            self._active = None
            a.csv.flush()
            os.fsync(a.csv.fileno())
            a.csv.close()
            a.meta.update(final)
            a.meta.update(ended_at=time.time(), n_samples=a.n_rows, lost_samples=a.lost)
            a.meta["status"] = "finishing"
            _write_json_atomic(a.path / META, a.meta)
        worker = threading.Thread(
            target=self._finalise, args=(a, on_done), name=f"flexlab-run-{a.run_id}", daemon=True
        )
        self._finishers = [t for t in self._finishers if t.is_alive()] + [worker]
        worker.start()
        if wait:
            worker.join()
        return a.run_id

    def _finalise(self, a: _Active, on_done: Callable[[int], None] | None) -> None:
        try:
            fields, data = load_csv(a.path / SAMPLES)
            a.meta["metrics"] = run_metrics(fields, data, a.meta.get("reference") or {})
        except Exception as exc:  # noqa: BLE001 - metrics are a bonus, the run is on disk
            log.warning("metrics of run %s failed: %s", a.run_id, exc)
            a.meta["metrics"] = {"error": f"{type(exc).__name__}: {exc}"}
        a.meta["status"] = "complete"
        with self._lock:
            _write_json_atomic(a.path / META, a.meta)
        if on_done is not None:
            on_done(a.run_id)

    def join(self, timeout: float | None = 5.0) -> None:
        """Wait for metadata writers still finishing (at shutdown)."""
        for t in list(self._finishers):
            t.join(timeout)
