"""``WS /api/stream``: every live sample, in batched frames (see ``server.stream``)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, WebSocket

router = APIRouter(prefix="/api", tags=["stream"])


@router.websocket("/stream")
async def stream_samples(
    websocket: WebSocket,
    decimate: Annotated[int, Query(ge=1, le=1000, description="keep every N-th sample")] = 1,
) -> None:
    """Frames ``{"seq", "first_sample", "decimate", "fields", "samples"}`` at the stream rate."""
    lab = websocket.app.state.lab
    await lab.stream.serve(websocket, decimate)
