"""The class queue: join, wait, confirm, leave; the lecturer's moves; the sessions log.

Students send their queue token (from ``POST /api/queue``) as ``Authorization: Bearer``; the
lecturer sends the lecturer token. ``GET /api/queue?since=<version>&wait_s=<s>`` is a long
poll: it answers as soon as the queue changes (or after ``wait_s``).
"""

from __future__ import annotations

import asyncio
import datetime as dt
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Header, Query, Request
from fastapi.responses import PlainTextResponse
from pydantic import BaseModel, ConfigDict, Field

from ..classroom.queue import ClassQueue, QueueError
from ..classroom.sessions import day_bounds, sessions_csv
from ..deps import LabDep, TokenDep
from ..schemas import ERROR_RESPONSES, ErrorBody

__all__ = ["router", "queue_of"]

RESPONSES: dict[int | str, dict[str, Any]] = {
    **ERROR_RESPONSES,
    503: {"model": ErrorBody, "description": "The queue is closed for maintenance."},
}
router = APIRouter(prefix="/api", tags=["queue"], responses=RESPONSES)

_NAME = Field(min_length=1, max_length=64, pattern=r"^[^\x00-\x1f\x7f]+$", examples=["group 3"])


class _In(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class _Out(BaseModel):
    model_config = ConfigDict(extra="allow")


class JoinRequest(_In):
    """Join the queue under a name (and the class code, where the lab sets one)."""

    name: str = _NAME
    code: str | None = Field(None, max_length=128, description="The class code, if required.")


class NameRequest(_In):
    name: str = _NAME


class MoveRequest(_In):
    name: str = _NAME
    position: int = Field(ge=1, le=10_000, description="1 = next in line.")


class ExtendRequest(_In):
    seconds: float = Field(gt=0.0, le=3600.0, description="[s] added to the running slot.")


class MaintenanceRequest(_In):
    on: bool
    message: str = Field("", max_length=500, pattern=r"^[^\x00-\x08\x0b-\x1f\x7f]*$")


class JoinOut(_Out):
    """Your place: keep ``token`` (it is your operator token when your turn comes)."""

    token: str
    name: str
    position: int = Field(description="0: it is your turn (confirm it); 1: next; ...")
    queue_size: int = Field(description="People waiting (the holder not counted).")
    eta_s: float = Field(description="[s] estimated wait until your turn.")
    phase: Literal["waiting", "offered", "active"]
    confirm_s: float


class WaitingOut(_Out):
    name: str
    position: int
    eta_s: float


class HolderOut(_Out):
    name: str
    role: Literal["student", "lecturer"]
    phase: Literal["offered", "active"]
    since: float
    slot_ends_at: float | None = Field(None, description="[s] epoch; None while paused.")
    time_left_s: float | None = None
    confirm_by: float | None = None
    confirm_left_s: float | None = None


class QueueOut(_Out):
    """The queue as everyone sees it (``you``: your own place, with your token)."""

    holder: HolderOut | None
    handover: dict[str, Any] | None
    waiting: list[WaitingOut]
    queue_size: int
    paused: bool
    maintenance: bool
    message: str | None
    slot_s: float
    confirm_s: float
    handover_s: float
    lease_ttl_s: float
    rejoin_block_s: float
    class_code_required: bool
    store_error: str | None = Field(
        None, description="Set while the lab database fails (the queue runs on in memory)."
    )
    rig_after_slot: dict[str, Any] | None = Field(
        None,
        description="How the last slot's end left the rig: homed (false when it could not be "
        "homed, e.g. in FAULT or ESTOP: the next student must reset it), mode, mode_reason.",
    )
    now: float = Field(description="[s] the server's clock (epoch) when this was taken.")
    version: int = Field(description="Changes whenever the queue does (for ?since=).")
    you: dict[str, Any] | None


class DoneOut(_Out):
    ok: bool = True
    name: str | None = None


class SessionOut(_Out):
    id: int
    name: str
    role: Literal["student", "lecturer"]
    offered_at: float
    from_: float = Field(alias="from")
    to: float | None
    confirmed: bool
    ended: str | None
    detail: str | None
    runs: list[dict[str, Any]]


#: The console's per-tab id (random, in the tab's sessionStorage): a revoke's rejoin block
#: follows the tab, so typing another name in it does not get round the block.
TabDep = Annotated[
    str | None,
    Header(alias="X-Flexlab-Tab", max_length=64, description="The browser tab's own id."),
]


def queue_of(lab: Any) -> ClassQueue:
    return lab.lease.queue


def _classroom(request: Request) -> Any:
    return getattr(request.app.state, "classroom", None)


@router.get("/queue", response_model=QueueOut)
async def read_queue(
    request: Request,
    lab: LabDep,
    token: TokenDep,
    since: Annotated[int | None, Query(ge=0, le=2**62, description="Version seen.")] = None,
    wait_s: Annotated[float, Query(ge=0.0, le=30.0, description="[s] long-poll.")] = 0.0,
) -> dict[str, Any]:
    """Who operates and for how long, who waits (position, ETA [s]); long-poll with ``since``."""
    room = _classroom(request)
    if since is not None and room is not None:
        await room.wait_change(since, wait_s)
    return await asyncio.to_thread(queue_of(lab).snapshot, token)


@router.post("/queue", response_model=JoinOut, responses={429: {"model": ErrorBody}})
def join_queue(
    request: Request, lab: LabDep, body: JoinRequest, token: TokenDep, tab: TabDep = None
) -> dict[str, Any]:
    """Join at the back (the same person, by token or name, keeps their one place). 429 with
    ``Retry-After`` when the queue is full (``FLEXLAB_QUEUE_MAX``) or one address joins too
    often (``FLEXLAB_JOIN_BURST``, then ``FLEXLAB_JOIN_RATE_PER_S``)."""
    room = _classroom(request)
    if room is not None and request.client is not None:
        room.check_join_rate(request.client.host)
    return queue_of(lab).join(body.name, token, body.code, tab)


@router.delete("/queue", response_model=DoneOut)
def leave_queue(lab: LabDep, token: TokenDep) -> dict[str, Any]:
    """Leave the queue, or give your slot up (your queue token)."""
    return {"name": queue_of(lab).leave(token)}


@router.post("/queue/confirm", response_model=JoinOut)
def confirm_turn(lab: LabDep, token: TokenDep) -> dict[str, Any]:
    """Take the slot you are offered (within ``confirm_s``); it starts now."""
    q = queue_of(lab)
    q.confirm(token)
    return q.place(token)


@router.post("/queue/skip", response_model=DoneOut)
def skip_holder(lab: LabDep, token: TokenDep) -> dict[str, Any]:
    """Lecturer: skip whoever holds or is offered the slot."""
    return {"name": queue_of(lab).skip(token)}


@router.post("/queue/remove", response_model=DoneOut)
def remove_student(lab: LabDep, body: NameRequest, token: TokenDep) -> dict[str, Any]:
    """Lecturer: remove someone (blocked from rejoining for ``rejoin_block_s``)."""
    return {"name": queue_of(lab).remove(token, body.name)}


@router.post("/queue/move", response_model=DoneOut)
def move_student(lab: LabDep, body: MoveRequest, token: TokenDep) -> dict[str, Any]:
    """Lecturer: move a waiting person to ``position``."""
    position = queue_of(lab).move(token, body.name, body.position)
    return {"name": body.name, "position": position}


@router.post("/queue/extend", response_model=DoneOut)
def extend_slot(lab: LabDep, body: ExtendRequest, token: TokenDep) -> dict[str, Any]:
    """Lecturer: give the running slot more time."""
    slot = queue_of(lab).extend(token, body.seconds)
    return {"name": slot.name, "slot_ends_at": slot.deadline}


@router.post("/queue/pause", response_model=DoneOut)
def pause_queue(lab: LabDep, token: TokenDep) -> dict[str, Any]:
    """Lecturer: freeze every slot clock; no offers until resumed."""
    queue_of(lab).pause(token)
    return {}


@router.post("/queue/resume", response_model=DoneOut)
def resume_queue(lab: LabDep, token: TokenDep) -> dict[str, Any]:
    """Lecturer: the clocks run again."""
    queue_of(lab).resume(token)
    return {}


@router.put("/maintenance", response_model=DoneOut)
def set_maintenance(lab: LabDep, body: MaintenanceRequest, token: TokenDep) -> dict[str, Any]:
    """Lecturer: close the queue to students (``on``), with a message for everyone."""
    queue_of(lab).set_maintenance(token, body.on, body.message)
    return {"maintenance": body.on, "message": body.message or None}


def _day(day: dt.date) -> tuple[float, float]:
    if not 1970 <= day.year <= 9998:  # epoch seconds, and a next day that exists
        raise QueueError(422, "invalid", "day: a date from 1970 to 9998", "day")
    return day_bounds(day)


def _range(
    day: dt.date | None, since: float | None, until: float | None
) -> tuple[float | None, float | None]:
    if day is not None:
        return _day(day)
    return since, until


@router.get("/sessions", response_model=list[SessionOut])
def read_sessions(
    lab: LabDep,
    token: TokenDep,
    day: Annotated[dt.date | None, Query(description="Server-local day, YYYY-MM-DD.")] = None,
    since: Annotated[float | None, Query(ge=0, le=1e11, description="[s] epoch.")] = None,
    until: Annotated[float | None, Query(ge=0, le=1e11, description="[s] epoch.")] = None,
) -> list[dict[str, Any]]:
    """Lecturer: every slot (who, from, to, how it ended, its runs), oldest first."""
    q = queue_of(lab)
    q.require_lecturer(token)
    lo, hi = _range(day, since, until)
    return [r.to_json() for r in q.sessions(token, lo, hi)]


@router.get("/sessions.csv", response_class=PlainTextResponse)
def export_sessions(
    lab: LabDep,
    token: TokenDep,
    day: Annotated[dt.date | None, Query(description="Server-local day (default today).")] = None,
) -> PlainTextResponse:
    """Lecturer: the day's sessions log as CSV."""
    q = queue_of(lab)
    q.require_lecturer(token)
    day = day or dt.date.today()
    text = sessions_csv(q.sessions(token, *_day(day)))
    return PlainTextResponse(
        text,
        media_type="text/csv",
        headers={"Content-Disposition": f'attachment; filename="sessions-{day}.csv"'},
    )
