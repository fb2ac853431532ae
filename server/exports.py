"""A recorded run as files for the tools of the field: CSV with units, MCAP, MATLAB, a zip.

Every export carries the run's full metadata (``export_meta``): controller and the gains over
time, reference, rig and model parameters, operator, events, transitions, cycle statistics.

- CSV: the recorder's rows unchanged (shortest round-trip floats), units in the header names
  (``hub_angle [rad]``), the metadata beside it as ``<stem>.meta.json``.
- MCAP (Foxglove, Lichtblick, PlotJuggler): channel ``/flexlab/samples`` (JSON messages, a JSON
  Schema built from the sample columns with their units), channel ``/flexlab/events`` (gain
  and controller changes, reference changes, supervisor transitions), and the metadata as MCAP
  metadata records (one per section, values as JSON text) plus ``meta.json`` as an attachment.
- MAT v5 (``scipy.io.savemat``): one variable per column, a ``meta`` struct and a ``units``
  struct.
- zip: several runs in any of those formats, each in its own folder, for a report appendix.

Each ``iter_*`` yields the file's bytes as it is produced, so a response can stream it.
"""

from __future__ import annotations

import json
import math
import re
import shutil
import tempfile
import time
import zipfile
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import IO, Any, Literal

import numpy as np

from .recorder import json_safe
from .run_data import RunData, controller_text, open_run

__all__ = [
    "Format",
    "FORMATS",
    "MEDIA_TYPES",
    "export_meta",
    "iter_csv",
    "iter_mcap",
    "iter_mat",
    "iter_zip",
    "write_export",
    "export_filename",
    "SAMPLES_TOPIC",
    "EVENTS_TOPIC",
]

Format = Literal["csv", "mcap", "mat"]
FORMATS: tuple[Format, ...] = ("csv", "mcap", "mat")
MEDIA_TYPES = {
    "csv": "text/csv",
    "mcap": "application/x-mcap",
    "mat": "application/x-matlab-data",
    "zip": "application/zip",
    "json": "application/json",
}
SAMPLES_TOPIC = "/flexlab/samples"
EVENTS_TOPIC = "/flexlab/events"
_EXPORT_FORMAT = "flexlab-run/1"
_BLOCK = 1 << 16


# --- metadata ------------------------------------------------------------------------------
def export_meta(run: RunData) -> dict[str, Any]:
    """The metadata every export holds: meta.json plus what is derived from the files (units,
    the gains over time, events placed in run time, cycle statistics)."""
    t = run.columns(["t"])["t"] if "t" in run.fields else np.empty(0)
    meta = run.meta
    cycle = {
        "n_samples": meta.get("n_samples"),
        "lost_samples": meta.get("lost_samples"),
        "rate_hz": meta.get("rate_hz"),
        "loop_timing": meta.get("loop_timing"),
        "recorded_timing": (meta.get("metrics") or {}).get("timing"),
    }
    return json_safe(
        {
            "format": _EXPORT_FORMAT,
            "run_id": run.run_id,
            "exported_at": time.time(),
            "columns": [{"name": n, "unit": run.units.get(n, "")} for n in run.fields],
            "units": {n: run.units.get(n, "") for n in run.fields},
            "gain_history": run.gain_history(t),
            "timeline": run.events_timeline(t),
            "cycle_statistics": cycle,
            "run": meta,
        }
    )


def export_filename(run_id: int, fmt: str) -> str:
    return f"run-{int(run_id):06d}.{fmt}"


class _Spool:
    """A write-only stream that keeps what was written until ``take()``. It knows its position
    (the MCAP and zip writers ask) and cannot seek (so zipfile streams with data descriptors).
    Not an io.RawIOBase on purpose: mcap's Writer would wrap one in a buffer it never flushes.
    """

    def __init__(self) -> None:
        self._parts: list[bytes] = []
        self._pos = 0

    def writable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return False

    def flush(self) -> None:
        pass

    def write(self, b: Any) -> int:
        data = bytes(b)
        self._parts.append(data)
        self._pos += len(data)
        return len(data)

    def tell(self) -> int:
        return self._pos

    def take(self) -> bytes:
        data = b"".join(self._parts)
        self._parts.clear()
        return data


class _Counted:
    """A write-through view of ``target`` that counts bytes (a zip entry cannot ``tell``)."""

    def __init__(self, target: IO[bytes]) -> None:
        self._target = target
        self._pos = 0

    def write(self, b: Any) -> int:
        n = self._target.write(b)
        self._pos += len(b)
        return n

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        self._target.flush()


# --- CSV ------------------------------------------------------------------------------------
def csv_header(run: RunData) -> str:
    """``t [s],hub_angle [rad],...`` (dimensionless columns say ``[1]``)."""
    return ",".join(f"{n} [{run.units.get(n, '')}]" for n in run.fields) + "\n"


def _csv_parts(run: RunData, out: IO[bytes]) -> Iterator[None]:
    out.write(csv_header(run).encode())
    yield
    if not run.final:  # a growing file: whole lines only, as parsed
        for lines in run.iter_lines():
            out.write(("\n".join(lines) + "\n").encode())
            yield
        return
    # A closed file: its bytes as they are, up to the last complete line (memory: one block).
    with open(run.csv_path, "rb") as f:
        end = f.seek(0, 2)
        f.seek(max(run.data_offset, end - _BLOCK))
        tail = f.read()
        end -= len(tail) - (tail.rfind(b"\n") + 1)
        f.seek(run.data_offset)
        left = max(0, end - run.data_offset)
        while left > 0:
            block = f.read(min(_BLOCK * 16, left))
            if not block:
                break
            left -= len(block)
            out.write(block)
            yield


def iter_csv(run: RunData) -> Iterator[bytes]:
    """The run's CSV with units in the header; rows exactly as recorded."""
    yield from _drain(_csv_parts, run)


def _drain(parts: Any, *args: Any) -> Iterator[bytes]:
    spool = _Spool()
    for _ in parts(*args, spool):
        data = spool.take()
        if data:
            yield data
    data = spool.take()
    if data:
        yield data


# --- MCAP -----------------------------------------------------------------------------------
def sample_json_schema(run: RunData) -> dict[str, Any]:
    """JSON Schema of one sample message: one number per column, its unit in ``unit`` and in
    the description (what Foxglove and PlotJuggler show).

    Foxglove/Lichtblick read a JSON Schema into message fields and refuse a ``type`` that is
    not one plain type name (``["number", "null"]`` is an error there), and an object with no
    ``properties``: every field here has one type. A non-finite value is sent as null.
    """
    props = {}
    for n in run.fields:
        unit = run.units.get(n, "")
        props[n] = {
            "type": "number",
            "unit": unit,
            "description": f"{n.replace('_', ' ')} [{unit}]" if unit else n.replace("_", " "),
        }
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "flexlab.Sample",
        "description": "One control-loop cycle of the FlexLink rig (SI units; null = not finite)",
        "type": "object",
        "properties": props,
        "required": list(run.fields),
    }


EVENT_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "flexlab.Event",
    "description": "Something that happened during a run: gains/controller/reference change or "
    "a supervisor transition",
    "type": "object",
    "properties": {
        "kind": {"type": "string", "description": "gains, controller, reference, transition…"},
        "t_s": {"type": "number", "unit": "s", "description": "from the run's first row [s]"},
        "placed": {"type": "boolean", "description": "false: time unknown, t_s is 0"},
        "seq": {"type": "integer", "description": "loop cycle it took effect at (-1: unknown)"},
        "text": {"type": "string", "description": "a one-line summary"},
        "detail": {"type": "string", "description": "the event as recorded, JSON text"},
    },
    "required": ["kind", "t_s", "placed", "seq", "text", "detail"],
}


def _event_text(e: dict[str, Any]) -> str:
    """``gains kp=2 kd=0.6``, ``transition RUNNING → IDLE (run complete)``."""
    kind = str(e.get("kind", "event"))
    if kind == "transition":
        return f"transition {e.get('from')} → {e.get('to')} ({e.get('reason', '')})"
    if isinstance(e.get("gains"), dict):
        return controller_text({"name": kind, "gains": e["gains"]})
    if isinstance(e.get("reference"), dict):
        return f"reference {e['reference'].get('kind', '')}"
    return kind


_NONFINITE = {"nan", "inf", "-inf", "+inf", "NaN", "Infinity", "-Infinity"}


def _ns(seconds: float) -> int:
    return max(0, int(round(seconds * 1e9)))


def _flat_strings(value: Any, prefix: str = "") -> dict[str, str]:
    """A nested JSON value as MCAP metadata (string → string): dicts flattened to dotted keys,
    lists and leaves as JSON text."""
    if isinstance(value, dict):
        out: dict[str, str] = {}
        for k, v in value.items():
            out.update(_flat_strings(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    if isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
        out = {}
        for k, v in enumerate(value):  # events, transitions: one key group per item
            out.update(_flat_strings(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    text = value if isinstance(value, str) else json.dumps(value)
    return {prefix or "value": text}


def _mcap_parts(run: RunData, out: IO[bytes]) -> Iterator[None]:
    from mcap.writer import CompressionType, Writer

    meta = export_meta(run)
    w = Writer(_Counted(out), compression=CompressionType.ZSTD)  # all three viewers read zstd
    w.start(profile="", library=f"flexlab {run.meta.get('software_version', '')}".strip())
    sid = w.register_schema(
        "flexlab.Sample", "jsonschema", json.dumps(sample_json_schema(run)).encode()
    )
    eid = w.register_schema("flexlab.Event", "jsonschema", json.dumps(EVENT_SCHEMA).encode())
    samples = w.register_channel(SAMPLES_TOPIC, "json", sid, {"units": json.dumps(meta["units"])})
    events = w.register_channel(EVENTS_TOPIC, "json", eid)
    # One record for the run's scalar facts, one per structured section of meta.json.
    scalars = {k: v for k, v in meta["run"].items() if not isinstance(v, dict | list)}
    w.add_metadata("flexlab.run", _flat_strings(scalars))
    for section, value in meta["run"].items():
        if isinstance(value, dict | list):
            w.add_metadata(f"flexlab.{section}", _flat_strings(value))
    for key in ("units", "gain_history", "timeline", "cycle_statistics"):
        w.add_metadata(f"flexlab.{key}", _flat_strings(meta[key]))
    w.add_metadata("flexlab.export", {"format": meta["format"], "run_id": str(meta["run_id"])})
    wall0 = float(run.meta.get("started_at") or 0.0)
    meta_bytes = json.dumps(meta, indent=2).encode()
    w.add_attachment(_ns(time.time()), _ns(wall0), "meta.json", "application/json", meta_bytes)
    yield
    # Events in time order, merged with the samples so chunks stay time-ordered.
    pending = [e for e in meta["timeline"] if e.get("t_s") is not None]
    unplaced = [e for e in meta["timeline"] if e.get("t_s") is None]
    k_event = 0

    def event_message(e: dict[str, Any], seq: int) -> None:
        t_s = e.get("t_s")
        body = {
            "kind": str(e.get("kind", "event")),
            "t_s": float(t_s) if t_s is not None else 0.0,
            "placed": t_s is not None,
            "seq": int(e["seq"]) if isinstance(e.get("seq"), int | float) else -1,
            "text": _event_text(e),
            "detail": json.dumps(e),
        }
        log = _ns(wall0 + (t_s or 0.0))
        w.add_message(events, log, json.dumps(body).encode(), log, seq)

    # The CSV's own text of each number goes into the message, so it holds exactly the
    # recorded float; "nan"/"inf" (the only tokens with an "n") become null.
    template = "{" + ",".join(f"{json.dumps(n)}:%s" for n in run.fields) + "}"
    i_t = run.col("t")
    row = 0
    t_first: float | None = None
    for lines in run.iter_lines():
        for line in lines:
            cells = line.split(",")
            if "n" in line:
                cells = ["null" if c in _NONFINITE else c for c in cells]
            body = template % tuple(cells)
            t = float(cells[i_t]) if cells[i_t] != "null" else (t_first or 0.0)
            if t_first is None:
                t_first = t
            t_s = t - t_first
            while k_event < len(pending) and pending[k_event]["t_s"] <= t_s:
                event_message(pending[k_event], k_event)
                k_event += 1
            log = _ns(wall0 + t_s)
            w.add_message(samples, log, body.encode(), log, row)
            row += 1
        yield
    for e in pending[k_event:] + unplaced:
        event_message(e, k_event)
        k_event += 1
    w.finish()
    yield


def iter_mcap(run: RunData) -> Iterator[bytes]:
    """The run as an MCAP file (see the module docstring for its channels and metadata)."""
    yield from _drain(_mcap_parts, run)


# --- MAT ------------------------------------------------------------------------------------
_MAT_NAME = re.compile(r"[^A-Za-z0-9_]")


def _mat_name(key: str) -> str:
    """A valid MATLAB identifier (letters, digits, _; starting with a letter; ≤ 63 chars)."""
    name = _MAT_NAME.sub("_", str(key)) or "x"
    if not name[0].isalpha():
        name = "x" + name
    return name[:63]


def _mat_value(value: Any) -> Any:
    """JSON-like data as what savemat writes as structs, cells, strings and doubles."""
    if value is None:
        return np.empty((0, 0))
    if isinstance(value, bool):
        return value
    if isinstance(value, int | float):
        return float(value) if math.isfinite(value) else np.nan
    if isinstance(value, str):
        return value
    if isinstance(value, dict):
        out: dict[str, Any] = {}
        for k, v in value.items():
            name = _mat_name(k)
            while name in out:  # two keys that sanitise alike
                name = name[:60] + "_"
            out[name] = _mat_value(v)
        return out
    if isinstance(value, list | tuple):
        items = list(value)
        if items and all(isinstance(v, int | float) and not isinstance(v, bool) for v in items):
            return np.asarray(items, dtype=float)
        cell = np.empty((len(items),), dtype=object)
        for k, v in enumerate(items):
            cell[k] = _mat_value(v)
        return cell
    return str(value)


def write_mat(run: RunData, out: IO[bytes] | str | Path) -> None:
    """Write the run as MAT v5: a variable per column (double column vectors), ``meta`` and
    ``units`` structs (``meta.run`` is meta.json; ``meta.gain_history``, ``meta.timeline``)."""
    from scipy.io import savemat

    cols = run.columns()
    meta = export_meta(run)
    variables: dict[str, Any] = {}
    for name in run.fields:
        variables[_mat_name(name)] = np.asarray(cols[name]).reshape(-1, 1)
    for reserved in ("meta", "units"):
        if reserved in variables:  # a column called meta would be shadowed otherwise
            variables[reserved + "_"] = variables.pop(reserved)
    variables["meta"] = _mat_value(meta)
    variables["units"] = {_mat_name(n): u for n, u in meta["units"].items()}
    savemat(out, variables, format="5", long_field_names=True, do_compression=True,
            oned_as="column")  # fmt: skip


def iter_mat(run: RunData) -> Iterator[bytes]:
    """The run as a MAT v5 file (written to a temporary file, then streamed)."""
    with tempfile.TemporaryFile() as tmp:
        write_mat(run, tmp)
        tmp.seek(0)
        while block := tmp.read(_BLOCK):
            yield block


# --- zip ------------------------------------------------------------------------------------
def _zip_parts(runs: Sequence[RunData], fmt: Format, out: IO[bytes]) -> Iterator[None]:
    with zipfile.ZipFile(out, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=6) as zf:
        index = []
        for run in runs:
            folder = f"run-{run.run_id:06d}"
            index.append({"run_id": run.run_id, "folder": folder, "label": run.label()})
            zf.writestr(f"{folder}/meta.json", json.dumps(export_meta(run), indent=2))
            yield
            name = f"{folder}/{export_filename(run.run_id, fmt)}"
            with zf.open(name, "w", force_zip64=True) as entry:
                if fmt == "csv":
                    yield from _csv_parts(run, entry)
                elif fmt == "mcap":
                    yield from _mcap_parts(run, entry)
                else:
                    with tempfile.TemporaryFile() as tmp:
                        write_mat(run, tmp)
                        tmp.seek(0)
                        while block := tmp.read(_BLOCK):
                            entry.write(block)
                            yield
        zf.writestr("index.json", json.dumps({"format": fmt, "runs": index}, indent=2))
    yield


def iter_zip(runs: Sequence[RunData], fmt: Format) -> Iterator[bytes]:
    """Several runs in one zip: ``run-NNNNNN/meta.json`` and ``run-NNNNNN/run-NNNNNN.<fmt>``
    each, and ``index.json`` listing them."""
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    yield from _drain(_zip_parts, runs, fmt)


# --- files (the CLI) ------------------------------------------------------------------------
def write_export(run_dir: Path, fmt: Format, out_path: Path) -> list[Path]:
    """Write one run as ``fmt`` to ``out_path``; CSV also writes ``<stem>.meta.json`` beside
    it (MCAP and MAT hold their metadata inside). Returns the files written."""
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    run = open_run(run_dir)
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    producer = {"csv": iter_csv, "mcap": iter_mcap, "mat": iter_mat}[fmt]
    tmp = out_path.with_name(out_path.name + ".part")
    with open(tmp, "wb") as f:
        for block in producer(run):
            f.write(block)
    shutil.move(tmp, out_path)
    written = [out_path]
    if fmt == "csv":
        side = out_path.with_name(out_path.stem + ".meta.json")
        side.write_text(json.dumps(export_meta(run), indent=2), encoding="utf-8")
        written.append(side)
    return written
