"""``/api/maps``: gain-map jobs (``server.maps``) and their figure and exports.

``POST /api/maps`` answers 202 with the job (``id``, ``status``, ``progress``); poll
``GET /api/maps/{id}`` for progress and, when ``status`` is ``done``, the map under
``result``. ``GET /api/maps/{id}.png?metric=settling_time_s`` draws it, ``.csv`` and ``.npz``
export it, ``DELETE /api/maps/{id}`` cancels it. No lease is needed: a map runs on a copy of
the simulated rig, never on the live one.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request, Response

from ..deps import LabDep, TokenDep
from ..errors import LabError
from ..maps import MapRequest, MapService, map_figure
from ..schemas import ERROR_RESPONSES

router = APIRouter(prefix="/api", tags=["maps"], responses=ERROR_RESPONSES)


def service(request: Request, lab: Any) -> MapService:
    """The app's map service (made on first use, one per app)."""
    state = request.app.state
    svc = getattr(state, "maps", None)
    if svc is None or svc.lab is not lab:
        svc = MapService(lab)
        state.maps = svc
    return svc


def client_of(request: Request, token: str | None) -> str:
    """Who asks: ``X-Client-Id`` if sent, else the bearer token, else the remote address."""
    given = request.headers.get("x-client-id")
    if given:
        return f"id:{given[:128]}"
    if token:
        return f"token:{token}"
    return f"addr:{request.client.host if request.client else '?'}"


@router.post("/maps", status_code=202)
def start_map(request: Request, lab: LabDep, token: TokenDep, body: MapRequest) -> dict[str, Any]:
    """Start a map (409 while this client's previous one is queued or running)."""
    return service(request, lab).submit(body, client_of(request, token))


def _split(job_ref: str) -> tuple[str, str]:
    base, dot, ext = job_ref.rpartition(".")
    return (base, ext) if dot else (job_ref, "")


_FORMATS = {
    200: {
        "description": "The job (JSON), or its figure or export for a .png/.csv/.npz suffix.",
        "content": {"application/json": {}, "image/png": {}, "text/csv": {},
                    "application/octet-stream": {}},
    }
}  # fmt: skip


@router.get("/maps/{job_ref}", response_model=None, responses=_FORMATS)
def read_map(
    request: Request, lab: LabDep, job_ref: str, metric: str = "settling_time_s"
) -> dict[str, Any] | Response:
    """The job (``status``: queued, running, done, failed, cancelled; ``progress`` 0..1;
    ``result`` when done), or with ``.png`` / ``.csv`` / ``.npz`` its figure or export."""
    job_id, ext = _split(job_ref)
    svc = service(request, lab)
    if ext == "":
        return svc.get(job_id).view()
    if ext not in ("png", "csv", "npz"):
        raise LabError(404, "not_found", f"no map format {ext!r}: png, csv or npz", "id")
    m = svc.done(job_id)
    if ext == "png":
        return Response(map_figure(m, metric), media_type="image/png")
    name = f"map-{job_id}.{ext}"
    headers = {"Content-Disposition": f'attachment; filename="{name}"'}
    if ext == "csv":
        return Response(m.to_csv(), media_type="text/csv", headers=headers)
    return Response(m.to_npz(), media_type="application/octet-stream", headers=headers)


@router.delete("/maps/{job_id}")
def cancel_map(request: Request, lab: LabDep, job_id: str) -> dict[str, Any]:
    """Cancel a queued or running map (a finished one is left as it is)."""
    return service(request, lab).cancel(job_id)
