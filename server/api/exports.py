"""Recorded runs as files, tables, figures and envelopes.

``GET /api/runs/{id}/data.mcap``, ``/data.mat``, ``/plot.png``, ``/envelope``;
``GET /api/runs/compare``, ``/api/runs/compare.png``, ``/api/runs/export.zip``.

Include this router before the runs router: ``/api/runs/compare`` must not be taken for
``/api/runs/{run_id}``. It reads the runs from the recorder's data directory only
(``app.state.lab.recorder.data_dir``), never from the live loop.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, Query
from fastapi import Path as PathParam
from fastapi.responses import Response, StreamingResponse
from starlette.requests import HTTPConnection

from ..envelopes import envelope
from ..errors import LabError
from ..exports import MEDIA_TYPES, export_filename, iter_mat, iter_mcap, iter_zip
from ..plots import compare_figure, figure_png, run_figure
from ..recorder import RunNotFound
from ..run_compare import MAX_RUNS, MIN_RUNS, compare_runs
from ..run_data import RunData, open_run, run_dir
from ..schemas import ERROR_RESPONSES

__all__ = ["router"]

router = APIRouter(prefix="/api/runs", tags=["exports"], responses=ERROR_RESPONSES)

RunId = Annotated[int, PathParam(ge=1, le=10**9, description="run id")]
_IDS_RE = re.compile(r"^\s*\d{1,10}\s*(,\s*\d{1,10}\s*)*$")
_MAX_ZIP_RUNS = 50
IdsQuery = Annotated[
    str,
    Query(
        max_length=200,
        description="comma-separated run ids, e.g. 3,5,8",
        examples=["1,2"],
    ),
]
DEFAULT_ENVELOPE_COLUMNS = "hub_angle,tip_angle,tip_deflection,torque,reference"


def _data_dir(conn: HTTPConnection) -> Path:
    """The recorder's data directory (the lab the app's lifespan built)."""
    return Path(conn.app.state.lab.recorder.data_dir)


DataDir = Annotated[Path, Depends(_data_dir)]


def _open(data_dir: Path, run_id: int, field: str = "run_id") -> RunData:
    try:
        return open_run(run_dir(data_dir, run_id))
    except (RunNotFound, OSError) as exc:
        raise LabError(404, "not_found", f"no run {run_id}", field) from exc


def _parse_ids(ids: str, *, at_least: int, at_most: int) -> list[int]:
    """``"3, 5,8"`` → [3, 5, 8] (first occurrence kept); 422 naming ``ids`` otherwise."""
    if not _IDS_RE.match(ids):
        raise LabError(422, "invalid", f"ids: expected comma-separated run ids, got {ids!r}", "ids")
    out: list[int] = []
    for part in ids.split(","):
        value = int(part)
        if not 1 <= value <= 10**9:
            raise LabError(422, "invalid", f"ids: {value} is not a run id (1..1e9)", "ids")
        if value not in out:
            out.append(value)
    if not at_least <= len(out) <= at_most:
        raise LabError(
            422, "invalid", f"ids: give {at_least}-{at_most} distinct runs, got {len(out)}", "ids"
        )
    return out


def _open_many(data_dir: Path, ids: list[int]) -> list[RunData]:
    missing = [i for i in ids if not (data_dir / f"run-{i:06d}").is_dir()]
    if missing:
        names = ", ".join(str(i) for i in missing)
        raise LabError(404, "not_found", f"no run {names}", "ids", missing=missing)
    return [_open(data_dir, i, "ids") for i in ids]


def _attachment(name: str) -> dict[str, str]:
    return {"Content-Disposition": f'attachment; filename="{name}"'}


def _inline(name: str) -> dict[str, str]:
    return {"Content-Disposition": f'inline; filename="{name}"'}


def _stream(blocks: Iterator[bytes], media: str, filename: str) -> StreamingResponse:
    return StreamingResponse(blocks, media_type=media, headers=_attachment(filename))


# A binary body declared as such, so that clients generated from the OpenAPI keep the bytes:
# with an empty schema, or a media type it does not know (image/png, application/zip ...),
# openapi-python-client drops the body. The real type comes first; the generic
# application/octet-stream beside it is the binary type every generator understands.
BINARY_SCHEMA: dict[str, Any] = {"schema": {"type": "string", "format": "binary"}}


def _binary(media_type: str, description: str) -> dict[int | str, dict[str, Any]]:
    content = {media_type: BINARY_SCHEMA, "application/octet-stream": BINARY_SCHEMA}
    return {200: {"content": content, "description": description}}


def _png(content: dict[str, Any]) -> dict[int | str, dict[str, Any]]:
    return _binary(next(iter(content)), "a PNG figure")


# Fixed paths first: /compare and /export.zip are not run ids.
@router.get("/compare")
def read_runs_compare(data_dir: DataDir, ids: IdsQuery) -> dict[str, Any]:
    """Side-by-side metrics of 2–6 runs: rise, settling, overshoot, peak deflection and
    torque, tracking rms, with each run's controller, gains (and their changes) and rig."""
    runs = _open_many(data_dir, _parse_ids(ids, at_least=MIN_RUNS, at_most=MAX_RUNS))
    return compare_runs(runs)


@router.get("/compare.png", response_class=Response, responses=_png({"image/png": {}}))
def read_runs_compare_png(
    data_dir: DataDir,
    ids: IdsQuery,
    align: Annotated[Literal["start", "step"], Query(description="t = 0 at")] = "start",
) -> Response:
    """2–6 runs overlaid (hub and tip angle, tip deflection, torque; references dashed)."""
    id_list = _parse_ids(ids, at_least=MIN_RUNS, at_most=MAX_RUNS)
    runs = _open_many(data_dir, id_list)
    png = figure_png(compare_figure(runs, align=align))
    name = "runs-" + "-".join(str(i) for i in id_list) + ".png"
    return Response(png, media_type="image/png", headers=_inline(name))


@router.get(
    "/export.zip",
    response_class=StreamingResponse,
    responses=_binary(MEDIA_TYPES["zip"], "a zip of runs"),
)
def download_runs_zip(
    data_dir: DataDir,
    ids: IdsQuery,
    format: Annotated[Literal["csv", "mcap", "mat"], Query(description="file format")] = "csv",
) -> StreamingResponse:
    """Several runs in one zip (each with its meta.json), for a report appendix."""
    id_list = _parse_ids(ids, at_least=1, at_most=_MAX_ZIP_RUNS)
    runs = _open_many(data_dir, id_list)
    name = "runs-" + "-".join(str(i) for i in id_list[:10]) + f"-{format}.zip"
    return _stream(iter_zip(runs, format), MEDIA_TYPES["zip"], name)


@router.get(
    "/{run_id}/data.mcap",
    response_class=StreamingResponse,
    responses=_binary(MEDIA_TYPES["mcap"], "MCAP file"),
)
def download_run_mcap(data_dir: DataDir, run_id: RunId) -> StreamingResponse:
    """The run as MCAP (Foxglove, Lichtblick, PlotJuggler): samples, events, metadata."""
    run = _open(data_dir, run_id)
    return _stream(iter_mcap(run), MEDIA_TYPES["mcap"], export_filename(run_id, "mcap"))


@router.get(
    "/{run_id}/data.mat",
    response_class=StreamingResponse,
    responses=_binary(MEDIA_TYPES["mat"], "MATLAB v5 file"),
)
def download_run_mat(data_dir: DataDir, run_id: RunId) -> StreamingResponse:
    """The run as a MATLAB v5 file: one variable per column, ``meta`` and ``units`` structs."""
    run = _open(data_dir, run_id)
    return _stream(iter_mat(run), MEDIA_TYPES["mat"], export_filename(run_id, "mat"))


@router.get("/{run_id}/plot.png", response_class=Response, responses=_png({"image/png": {}}))
def read_run_plot(data_dir: DataDir, run_id: RunId) -> Response:
    """The run against its reference: angles, tip deflection, torque; gain changes marked."""
    run = _open(data_dir, run_id)
    png = figure_png(run_figure(run))
    return Response(png, media_type="image/png", headers=_inline(f"run-{run_id:06d}.png"))


@router.get("/{run_id}/envelope")
def read_run_envelope(
    data_dir: DataDir,
    run_id: RunId,
    columns: Annotated[
        str, Query(max_length=2000, description="comma-separated column names")
    ] = DEFAULT_ENVELOPE_COLUMNS,
    t0: Annotated[
        float | None, Query(ge=0, le=1e7, allow_inf_nan=False, description="[s] from run start")
    ] = None,
    t1: Annotated[
        float | None, Query(ge=0, le=1e7, allow_inf_nan=False, description="[s] from run start")
    ] = None,
    px: Annotated[int, Query(ge=1, le=20_000, description="pixel columns")] = 1000,
) -> dict[str, Any]:
    """Min/max per pixel column of the window [t0, t1] (whole run by default), or the rows
    themselves when the window holds at most 2·px of them (``decimated: false``)."""
    run = _open(data_dir, run_id)
    names = [c.strip() for c in columns.split(",") if c.strip()]
    if not names:
        raise LabError(422, "invalid", "columns: give at least one column", "columns")
    unknown = [c for c in names if c not in run.fields]
    if unknown:
        raise LabError(
            422, "invalid",
            f"columns: unknown {', '.join(unknown)}; the run has {', '.join(run.fields)}",
            "columns",
        )  # fmt: skip
    if t0 is not None and t1 is not None and t1 < t0:
        raise LabError(422, "invalid", f"t1: {t1} is before t0 ({t0})", "t1")
    try:
        return envelope(run, names, t0_s=t0, t1_s=t1, px=px).to_json()
    except ValueError as exc:  # a window the run cannot give (message names t0/t1)
        raise LabError(422, "invalid", str(exc), "t1") from exc
