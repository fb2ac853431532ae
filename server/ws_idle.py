"""Websocket clients that stop reading give their slot back.

A client that completes the handshake and never reads fills its socket's buffers, then every
send to it waits; its slot (the stream's ``stream_max_clients``, the 3D view's relay cap) stays
taken for as long as the connection lives. ``send_within`` bounds each send by ``idle_s`` [s]
(``FLEXLAB_WS_IDLE_S``); past it the connection is aborted (``abort``: the TCP connection is
reset, unsent frames dropped) and ``ClientIdle`` is raised, so the caller frees the slot.
Clients that read but never answer a ping are closed by uvicorn's keepalive, which
``run_server`` sets from the same setting (``ping_settings``).
"""

from __future__ import annotations

import asyncio
import logging
from typing import Any

from starlette.websockets import WebSocket

__all__ = ["ClientIdle", "send_within", "abort", "ping_settings", "DEFAULT_IDLE_S"]

log = logging.getLogger("flexlab.ws")

DEFAULT_IDLE_S = 10.0


class ClientIdle(Exception):
    """A websocket client did not take a message within its idle limit (it was aborted)."""


def abort(ws: WebSocket) -> bool:
    """Reset the connection under ``ws`` at once (True if its transport was found).

    A close handshake would wait behind the unread frames; the transport is reached through
    the ASGI server's send callable (uvicorn's protocol object owns it)."""
    owner: Any = getattr(getattr(ws, "_send", None), "__self__", None)
    transport = getattr(owner, "transport", None)
    if transport is None or not hasattr(transport, "abort"):
        return False
    transport.abort()
    return True


async def send_within(ws: WebSocket, data: str | bytes, idle_s: float) -> None:
    """Send one message, or abort the client and raise ``ClientIdle`` after ``idle_s``."""
    send = ws.send_text(data) if isinstance(data, str) else ws.send_bytes(data)
    try:
        await asyncio.wait_for(send, idle_s)
    except TimeoutError:
        client = ws.client
        who = f"{client.host}:{client.port}" if client else "a client"
        log.warning("websocket %s %s took nothing for %g s: disconnected", ws.url.path, who, idle_s)
        abort(ws)
        raise ClientIdle(who) from None


def ping_settings(idle_s: float) -> dict[str, float]:
    """uvicorn's keepalive for ``idle_s``: a ping every half of it, answered within the other
    half, so a client that never answers is gone ``idle_s`` after its last pong at most."""
    half = max(0.5, idle_s / 2)
    return {"ws_ping_interval": half, "ws_ping_timeout": half}
