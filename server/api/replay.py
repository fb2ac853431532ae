"""Replay of recorded runs: the lecturer's show-to-everyone and each viewer's own 3D replay.

- ``GET /api/replay`` (no auth): the shared replay now (``active``, ``run_id``, ``t_s`` held
  ``since`` a wall time, ``t_now_s``, ``playing``, ``speed``, ``session``) — every console
  polls it and follows while ``active``.
- ``POST /api/replay {"run_id"}`` (lecturer token): show run N to everyone, from ``t_s``;
  ``PUT /api/replay`` play/pause/speed/time; ``DELETE /api/replay`` back to live.
- ``GET /api/replay/runs/{id}``: what a replay needs to start: duration, rows, rate, columns
  and the events to step to (gain changes, controller switches, faults, transitions).
- ``PUT /api/viz/views/{view}``: the 3D view of the page whose view tag is ``view`` (see
  ``server.viz.relay``) shows run N at ``t_s`` (playing or not) — only that viewer's;
  ``{"live": true}``: the live rig even while the lecturer shows a replay; ``DELETE``: follow
  the shared scene again; ``GET``: what that viewer's 3D view draws (tip, angles, time).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Body, Response
from fastapi import Path as PathParam
from pydantic import Field, model_validator
from starlette.requests import HTTPConnection

from ..deps import LecturerDep
from ..errors import LabError
from ..recorder import RunNotFound
from ..replay import SPEED_MAX, SPEED_MIN, ReplayClock, ReplayService
from ..schemas import ERROR_RESPONSES, _In, _Out
from ..viz.relay import scene_of
from ..viz.scene import VIEW_TAG_RE

__all__ = ["router", "replay_service"]

router = APIRouter(prefix="/api", tags=["replay"], responses=ERROR_RESPONSES)

RunId = Annotated[int, PathParam(ge=1, le=10**9, description="run id")]
ViewTag = Annotated[
    str,
    PathParam(
        min_length=16,
        max_length=64,
        pattern=VIEW_TAG_RE.pattern,
        description="the page's view tag (the ?view= of its /viser websocket)",
    ),
]


def replay_service(conn: HTTPConnection) -> ReplayService:
    """The app's replay service (made on first use: the recorder's data dir, the 3D scene)."""
    state = conn.app.state
    service = getattr(state, "replay_service", None)
    if service is None:
        service = ReplayService(Path(state.lab.recorder.data_dir), scene_of(conn.app))
        state.replay_service = service
    return service


class ReplayStart(_In):
    """Show a recorded run to every viewer."""

    run_id: int = Field(ge=1, le=10**9, description="the run to replay", examples=[3])
    t_s: float = Field(0.0, ge=0.0, le=1e7, description="[s] from the run's first row")
    playing: bool = Field(True, description="start playing (else paused at t_s)")
    speed: float = Field(1.0, ge=SPEED_MIN, le=SPEED_MAX, description="[-] replay speed")

    model_config = {"json_schema_extra": {"examples": [{"run_id": 3, "speed": 1.0}]}}


class ReplayUpdate(_In):
    """Change the shared replay: any of time, play/pause and speed."""

    t_s: float | None = Field(None, ge=0.0, le=1e7, description="[s] jump to this time")
    playing: bool | None = Field(None, description="play (true) or pause (false)")
    speed: float | None = Field(None, ge=SPEED_MIN, le=SPEED_MAX, description="[-] speed")

    model_config = {"json_schema_extra": {"examples": [{"playing": False, "t_s": 1.25}]}}


class ViewReplay(_In):
    """What one viewer's 3D view shows: run ``run_id`` at ``t_s``, or ``live``."""

    run_id: int | None = Field(None, ge=1, le=10**9, description="the run to replay")
    t_s: float = Field(0.0, ge=0.0, le=1e7, description="[s] from the run's first row")
    playing: bool = Field(False, description="advance from t_s at speed")
    speed: float = Field(1.0, ge=SPEED_MIN, le=SPEED_MAX, description="[-] replay speed")
    live: bool = Field(False, description="show the live rig even during a shared replay")

    model_config = {"json_schema_extra": {"examples": [{"run_id": 3, "t_s": 1.5, "playing": True}]}}

    @model_validator(mode="after")
    def _one_source(self) -> ViewReplay:
        if self.live == (self.run_id is not None):
            raise ValueError("give either run_id or live: true")
        return self


class ReplayState(_Out):
    """The shared replay (``active: false`` when none)."""

    active: bool = Field(description="a replay is shown to everyone")
    run_id: int | None = Field(None, description="the run replayed")
    t_s: float | None = Field(None, description="[s] replay time held at `since`")
    since: float | None = Field(None, description="[s] epoch wall time of the last change")
    t_now_s: float | None = Field(None, description="[s] replay time when this was answered")
    playing: bool | None = None
    speed: float | None = Field(None, description="[-] replay speed")
    duration_s: float | None = Field(None, description="[s] of the run")
    session: int | None = Field(None, description="a new number each time a replay starts")
    server_time: float | None = Field(None, description="[s] epoch time of this answer")


def _state(clock: ReplayClock | None) -> dict[str, Any]:
    return clock.to_json() if clock is not None else {"active": False}


def _frames(service: ReplayService, run_id: int, field: str = "run_id") -> Any:
    try:
        frames = service.frames(run_id)
    except (RunNotFound, OSError, KeyError) as exc:
        raise LabError(404, "not_found", f"no run {run_id}", field) from exc
    if not frames.run.final:
        raise LabError(409, "recording", f"run {run_id} is still recording", field)
    if frames.n_rows == 0:
        raise LabError(409, "empty", f"run {run_id} has no rows", field)
    return frames


def _check_t(t_s: float | None, duration_s: float) -> None:
    if t_s is not None and t_s > duration_s + 1e-9:
        raise LabError(
            422, "invalid", f"t_s: {t_s} is past the run's end ({duration_s:.6g} s)", "t_s"
        )


@router.get("/replay", response_model=ReplayState)
def read_replay(conn: HTTPConnection) -> dict[str, Any]:
    """The replay the lecturer shows to everyone, if any (no token needed)."""
    return _state(replay_service(conn).shared)


@router.post("/replay", response_model=ReplayState)
def start_replay(
    conn: HTTPConnection,
    _lecturer: LecturerDep,
    body: Annotated[ReplayStart, Body(openapi_examples={"run 3": {"value": {"run_id": 3}}})],
) -> dict[str, Any]:
    """Lecturer: every viewer's charts and 3D view follow run ``run_id`` until DELETE."""
    service = replay_service(conn)
    frames = _frames(service, body.run_id)
    _check_t(body.t_s, frames.duration_s)
    return _state(
        service.start_shared(body.run_id, t_s=body.t_s, playing=body.playing, speed=body.speed)
    )


@router.put("/replay", response_model=ReplayState)
def update_replay(
    conn: HTTPConnection,
    _lecturer: LecturerDep,
    body: Annotated[ReplayUpdate, Body(openapi_examples={"pause": {"value": {"playing": False}}})],
) -> dict[str, Any]:
    """Lecturer: play/pause, speed or time of the shared replay (409 when none is shown)."""
    service = replay_service(conn)
    clock = service.shared
    if clock is None:
        raise LabError(409, "no_replay", "no replay is shown to everyone (POST /api/replay)")
    _check_t(body.t_s, clock.duration_s)
    changes = body.model_dump(exclude_none=True)
    updated = service.update_shared(**changes)
    if updated is None:
        raise LabError(409, "no_replay", "no replay is shown to everyone (POST /api/replay)")
    return _state(updated)


@router.delete("/replay", response_model=ReplayState)
def end_replay(conn: HTTPConnection, _lecturer: LecturerDep) -> dict[str, Any]:
    """Lecturer: end the shared replay; every viewer is back on the live rig."""
    replay_service(conn).end_shared()
    return {"active": False}


@router.get("/replay/runs/{run_id}")
def read_replay_run(conn: HTTPConnection, run_id: RunId) -> dict[str, Any]:
    """What a replay of run ``run_id`` needs: duration [s], rows, rate [Hz], columns with
    units, controller, and the events to step to (``t_s`` [s] from the first row)."""
    frames = _frames(replay_service(conn), run_id)
    run = frames.run
    return {
        "run_id": run_id,
        "duration_s": frames.duration_s,
        "n_rows": frames.n_rows,
        "rate_hz": run.meta.get("rate_hz"),
        "fields": run.fields,
        "units": run.units,
        "controller": run.controller,
        "reference": run.reference,
        "events": frames.events(),
    }


# --- one viewer's own 3D view ------------------------------------------------------------
def _scene(conn: HTTPConnection) -> Any:
    scene = scene_of(conn.app)
    if scene is None or not hasattr(scene, "view_tags"):
        raise LabError(503, "no_3d", "the 3D view is not running here")
    return scene


def _scene_tags(conn: HTTPConnection, view: str) -> Any:
    scene = _scene(conn)
    if view not in scene.view_tags():
        raise LabError(
            404, "not_found", "no connected 3D view has this tag (open the 3D view first)", "view"
        )
    return scene


@router.put("/viz/views/{view}")
def set_view(
    conn: HTTPConnection,
    view: ViewTag,
    body: Annotated[ViewReplay, Body(openapi_examples={"run 3": {"value": {"run_id": 3}}})],
) -> dict[str, Any]:
    """This viewer's 3D view shows run ``run_id`` at ``t_s`` (or the live rig); the others'
    are untouched. The tag is the page's own secret: whoever has it is that page. A view not
    connected yet (its iframe still loading) gets a replay when it connects, within
    ``VIEW_GRACE_S``; ``connected`` says which (the console sends its state again every few
    seconds, which also covers ``live``)."""
    service = replay_service(conn)
    connected = view in _scene(conn).view_tags()
    if body.live:
        service.view_live(view)
        return {"view": "live", "connected": connected}
    assert body.run_id is not None
    frames = _frames(service, body.run_id)
    _check_t(body.t_s, frames.duration_s)
    try:
        clock = service.set_view(
            view, body.run_id, t_s=body.t_s, playing=body.playing, speed=body.speed
        )
    except OverflowError as exc:
        raise LabError(409, "too_many", str(exc), "view") from exc
    return {"view": "replay", "connected": connected, **clock.to_json()}


@router.delete("/viz/views/{view}", status_code=204)
def clear_view(conn: HTTPConnection, view: ViewTag) -> Response:
    """This viewer's 3D view follows the shared scene again (live, or the lecturer's replay)."""
    replay_service(conn).clear_view(view)
    return Response(status_code=204)


@router.get("/viz/views/{view}")
def read_view(conn: HTTPConnection, view: ViewTag) -> dict[str, Any]:
    """What this viewer's 3D view draws now: ``source`` (shared / replay / live), ``t`` [s],
    hub and reference angles [rad], tip [m] as drawn, and its replay clock if any."""
    scene = _scene_tags(conn, view)
    snap = scene.view_snapshot(view)
    if snap is None:
        raise LabError(404, "not_found", "no connected 3D view has this tag", "view")
    clock = replay_service(conn).view(view)
    return {**snap, "clock": clock.to_json() if clock is not None else None}
