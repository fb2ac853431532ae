"""Recorded runs: ``GET /api/runs``, ``/api/runs/{id}``, ``/api/runs/{id}/data.csv``."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Query
from fastapi import Path as PathParam
from fastapi.responses import StreamingResponse

from ..deps import LabDep
from ..errors import LabError
from ..recorder import RunNotFound, csv_filename
from ..schemas import ERROR_RESPONSES, RunMeta

router = APIRouter(prefix="/api", tags=["runs"], responses=ERROR_RESPONSES)

RunId = Annotated[int, PathParam(ge=1, le=10**9, description="run id")]
_SUMMARY_KEYS = (
    "id", "status", "started_at", "ended_at", "n_samples", "duration_s", "requested_duration_s",
    "controller", "reference", "end_reason", "mode_after", "operator", "metrics",
    "cycles_executed", "cycles_skipped", "rows_recorded", "samples_lost", "lost_samples",
    "csv_filename", "recording_error",
)  # fmt: skip


def _meta(lab: Any, run_id: int) -> dict[str, Any]:
    try:
        return lab.recorder.get(run_id)
    except RunNotFound as exc:
        raise LabError(404, "not_found", f"no run {run_id}", "run_id") from exc


@router.get("/runs", response_model=list[RunMeta])
def list_runs(
    lab: LabDep,
    operator: Annotated[
        str | None, Query(max_length=64, description="only the runs of this operator")
    ] = None,
) -> list[dict[str, Any]]:
    """Every recorded run, oldest first (summary: see the run itself for everything)."""
    runs = lab.recorder.list_runs()
    if operator is not None:
        runs = [m for m in runs if m.get("operator") == operator]
    return [{k: m.get(k) for k in _SUMMARY_KEYS} for m in runs]


@router.get("/runs/{run_id}", response_model=RunMeta)
def read_run(lab: LabDep, run_id: RunId) -> dict[str, Any]:
    """A run's metadata: controller, gains, reference, model, backend, timing, faults, metrics."""
    return _meta(lab, run_id)


def _read_upto(path: Path, size: int, chunk: int = 1 << 16) -> Iterator[bytes]:
    with open(path, "rb") as f:
        left = size
        while left > 0:
            data = f.read(min(chunk, left))
            if not data:
                return
            left -= len(data)
            yield data


@router.get(
    "/runs/{run_id}/data.csv",
    response_class=StreamingResponse,
    responses={
        200: {
            "content": {"text/csv": {"schema": {"type": "string"}}},
            "description": "samples, one row per cycle",
        }
    },
)
def download_run_csv(lab: LabDep, run_id: RunId) -> StreamingResponse:
    """The run's samples as CSV: header ``name [unit]`` (SI; ``[1]`` dimensionless), ``t`` from
    0 at the run's first sample (``t0_s`` in the metadata is the loop time it had); a growing
    file while recording."""
    _meta(lab, run_id)
    path = lab.recorder.csv_path(run_id)
    size = path.stat().st_size
    return StreamingResponse(
        _read_upto(path, size),
        media_type="text/csv",
        headers={"Content-Disposition": f'attachment; filename="{csv_filename(run_id)}"'},
    )
