"""``GET /api/bus``: where the rig's NATS bus is and how to read it (see ``server.bus``)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request
from pydantic import BaseModel, Field

from ..errors import LabError
from ..schemas import ErrorBody

router = APIRouter(prefix="/api", tags=["bus"])


class ViewerCredentials(BaseModel):
    """The subscribe-only user: public by design (a permission boundary, not a secret)."""

    user: str
    password: str | None = None


class BusOut(BaseModel):
    url: str = Field(description="NATS URL for clients with a NATS library (nats://host:port)")
    ws_url: str | None = Field(description="nats-server's websocket, for browsers")
    rig_id: str = Field(description="this rig's subject token")
    subjects: dict[str, str] = Field(description="samples, state, events, scene, snapshot")
    viewer: ViewerCredentials | None = Field(description="subscribe-only credentials")
    embedded: bool = Field(description="the nats-server is this server's child")
    stats: dict[str, Any] = Field(description="the publisher's counters (frames, dropped...)")
    server_pid: int | None = Field(None, description="the embedded nats-server's process")
    server_restarts: int | None = Field(None, description="times it was started again")
    foxglove_port: int | None = Field(None, description="Foxglove live's port, when on")


@router.get(
    "/bus",
    response_model=BusOut,
    responses={503: {"model": ErrorBody, "description": "This server runs without a bus."}},
)
def bus_info(request: Request) -> dict[str, Any]:
    """Where the bus is: the viewer may subscribe to the public subjects and ask
    ``subjects.snapshot``, and may publish nothing else. 503 ``bus_off`` when this server
    runs without a bus (``FLEXLAB_BUS=false``, or nats-server could not start)."""
    bus = getattr(request.app.state, "bus", None)
    if bus is None:
        raise LabError(503, "bus_off", "this server runs without a bus", None)
    return bus.describe(request.url.hostname)
