"""``GET /api/health``: is the server up, in which mode is the loop, where is the E-STOP."""

from __future__ import annotations

from fastapi import APIRouter, Request

from ..schemas import HealthOut

router = APIRouter(prefix="/api", tags=["health"])


@router.get("/health", response_model=HealthOut)
async def read_health(request: Request) -> dict:
    """Liveness: software version, backend kind, loop mode (``stalled`` while the loop runs no
    cycles), uptime [s], and ``estop.http``: the rig core's own E-STOP URL, which bypasses
    this web server (POST, no token).

    Answered on the event loop itself, from shared memory only (never a worker thread, a
    lock or the loop's command pipe), so it is quick even when the rest of the server is not.
    """
    # The lab straight from the app (a sync dependency would run in the thread pool).
    out = request.app.state.lab.health(request.url.hostname)
    room = getattr(request.app.state, "classroom", None)
    if room is not None:  # the lab database (in memory: read without waiting on it)
        out["storage"] = room.storage()
    return out
