"""The 3D view on the console's port: routes for the scene's state and a relay to viser.

``router`` serves ``GET /api/viz`` (what the shared scene draws now, frame rate, viewers),
``GET /api/viz/model`` (the model the view draws), ``GET /viser/…`` (viser's client, proxied
from viser's own HTTP server) and ``WS /viser`` (the URL viser's client derives from
``/viser/``), relayed to viser's websocket with the ``viser-v<version>`` subprotocol.

The scene is a ``BeamScene`` in this process or a ``SceneProcess`` (the same scene in its own
process, fed from the shared ring). The app holds it and the relay's client cap in one typed
place: ``attach_scene(app, scene, max_relay_clients=...)`` stores them, ``scene_of(app)`` reads
the scene back. A browser beyond the cap is accepted and closed at once with 1013 "too many
clients" (a close with a reason, not a bare HTTP 403); a relay that ends for any reason releases
its slot, its upstream connection (so viser drops that client's state) and its tasks.

A page that wants its own replay in the 3D view opens the relay as ``/viser?view=<tag>`` (the
iframe passes ``?websocket=ws://…/viser?view=<tag>`` to viser's client). The relay puts a valid
tag on its upstream connection as the ``X-Flexlab-View`` header, and the scene reads it there
when viser reports the client (``BeamScene._view_tag``). The browser's own headers never reach
viser, so only the relay sets it; the tag is the page's secret (128 random bits, listed nowhere).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import threading
from dataclasses import dataclass, field
from typing import Any

import httpx
import numpy as np
import websockets
import websockets.asyncio.client
import websockets.exceptions
from fastapi import APIRouter, FastAPI, HTTPException, Request, WebSocket
from fastapi.responses import RedirectResponse, Response
from starlette.websockets import WebSocketDisconnect, WebSocketState

from controlcore.estimation import GaugeDecoupler
from controlcore.model import FlexLinkModel

from ..ws_idle import DEFAULT_IDLE_S, ClientIdle, send_within
from .process import SceneProcess
from .scene import VIEW_HEADER, VIEW_TAG_RE, BeamScene

#: What the routes serve: the scene in this process, or in its own.
SceneView = BeamScene | SceneProcess

__all__ = [
    "DEFAULT_MAX_RELAY_CLIENTS",
    "VIEW_HEADER",
    "RelayLimit",
    "SceneView",
    "attach_scene",
    "scene_of",
    "relay_limit_of",
    "model_summary",
    "router",
]

#: Viewers the relay admits by default: a class of 100 plus room for the lecturer's screens.
DEFAULT_MAX_RELAY_CLIENTS = 128
#: WebSocket close code for "try again later" (RFC 6455 §7.4.1), with its reason.
TRY_AGAIN_LATER = 1013

_HOP_HEADERS = {
    "connection",
    "keep-alive",
    "transfer-encoding",
    "upgrade",
    "proxy-connection",
    "te",
    "trailer",
    "content-length",
    "server",
    "date",
}


@dataclass
class RelayLimit:
    """The relay's cap and its live count (relays run on the event loop; the lock makes the
    counters safe to read from any thread)."""

    max_clients: int = DEFAULT_MAX_RELAY_CLIENTS
    idle_s: float = DEFAULT_IDLE_S  # [s] a browser that takes nothing this long is dropped
    active: int = 0
    refused: int = 0
    served: int = 0
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def __post_init__(self) -> None:
        if self.max_clients < 0:
            raise ValueError(f"max_relay_clients must be >= 0, got {self.max_clients}")

    def acquire(self) -> bool:
        with self._lock:
            if self.active >= self.max_clients:
                self.refused += 1
                return False
            self.active += 1
            self.served += 1
            return True

    def release(self) -> None:
        with self._lock:
            self.active -= 1

    def to_dict(self) -> dict[str, int]:
        with self._lock:
            return {
                "clients": self.active,
                "max_clients": self.max_clients,
                "refused": self.refused,
                "served": self.served,
            }


@dataclass(frozen=True)
class _VizState:
    scene: SceneView | None
    limit: RelayLimit


def attach_scene(
    app: FastAPI,
    scene: SceneView | None,
    *,
    max_relay_clients: int = DEFAULT_MAX_RELAY_CLIENTS,
    idle_s: float = DEFAULT_IDLE_S,
) -> None:
    """Give ``app`` its 3D scene (``None``: the view is off, its routes answer 503), the
    relay's cap and its idle limit [s] (``server.ws_idle``)."""
    app.state.viz_state = _VizState(scene, RelayLimit(max_relay_clients, idle_s))


def _state(app: Any) -> _VizState:
    st = getattr(app.state, "viz_state", None)
    if isinstance(st, _VizState):
        return st
    # An app that set ``app.state.viz`` itself (before attach_scene existed): adopt it once.
    legacy = getattr(app.state, "viz", None)
    st = _VizState(legacy if isinstance(legacy, BeamScene | SceneProcess) else None, RelayLimit())
    if st.scene is not None:
        app.state.viz_state = st
    return st


def scene_of(app: Any) -> SceneView | None:
    """The app's scene, or None when it has none."""
    return _state(app).scene


def relay_limit_of(app: Any) -> RelayLimit:
    """The app's relay cap and counters."""
    return _state(app).limit


def model_summary(model: FlexLinkModel, points: int = 101) -> dict[str, Any]:
    """What the console's model panel shows, from ``model``."""
    p = model.params
    r = np.linspace(0.0, p.beam_length, points)
    phi = model.deflection_row(r).T  # (n_modes, points)
    try:
        cond = float(
            GaugeDecoupler(p, n_modes=min(model.n_modes, len(p.gauge_positions))).condition_number
        )
    except ValueError:
        cond = math.inf
    return {
        **model.describe(),
        "mode_shapes": {"r": r.tolist(), "phi": phi.tolist()},
        "gauge_positions_m": list(p.gauge_positions),
        "decoupling_condition_number": cond if math.isfinite(cond) else None,
        "torque_limit": p.torque_limit,
        "params": p.to_dict(),
    }


router = APIRouter(tags=["3d view"])


def _scene_or_503(app: Any) -> SceneView:
    scene = scene_of(app)
    if scene is None:
        raise HTTPException(status_code=503, detail="the 3D view is not running")
    return scene


@router.get("/api/viz", summary="State of the 3D view")
def read_viz_state(request: Request) -> dict[str, Any]:
    """What the 3D view draws now: hub and reference angles [rad], tip position [m], frame rate,
    viewers, the relay's cap, ``scene_pid``: the process drawing it (the server's own, or
    its scene process with ``FLEXLAB_SCENE_PROCESS``), and ``scene_restarts``: how many
    times that process died and was replaced."""
    scene = _scene_or_503(request.app)
    out = scene.snapshot().to_dict()
    out["port"] = scene.port
    out["scene_pid"] = scene.pid if isinstance(scene, SceneProcess) else os.getpid()
    out["scene_restarts"] = scene.restarts if isinstance(scene, SceneProcess) else 0
    out["relay"] = relay_limit_of(request.app).to_dict()
    return out


@router.get("/api/viz/model", summary="Model summary drawn by the 3D view")
def read_viz_model(request: Request) -> dict[str, Any]:
    """Mode shapes φᵢ(r) (normalised φᵢ(L) = ±1), frequencies [rad/s], gauge positions [m] and
    the condition number of the gauge decoupling matrix of the model the 3D view draws."""
    return model_summary(_scene_or_503(request.app).model)


@router.get("/viser", include_in_schema=False)
def redirect_viser() -> RedirectResponse:
    return RedirectResponse("/viser/", status_code=307)


@router.get("/viser/{path:path}", include_in_schema=False)
async def proxy_viser_http(path: str, request: Request) -> Response:
    """viser's client (its single-file bundle and any asset), proxied from viser's HTTP server."""
    scene = _scene_or_503(request.app)
    url = f"http://127.0.0.1:{scene.port}/{path}"
    headers = {}
    if "accept-encoding" in request.headers:
        headers["accept-encoding"] = request.headers["accept-encoding"]
    try:
        async with (
            httpx.AsyncClient(timeout=10.0) as client,
            client.stream("GET", url, params=request.query_params, headers=headers) as upstream,
        ):
            # Raw bytes: keep viser's own compression and pass its encoding header on.
            body = b"".join([chunk async for chunk in upstream.aiter_raw()])
    except httpx.HTTPError as exc:
        raise HTTPException(status_code=502, detail=f"viser is not answering: {exc}") from exc
    out_headers = {k: v for k, v in upstream.headers.items() if k.lower() not in _HOP_HEADERS}
    out_headers["cache-control"] = "no-cache"
    return Response(content=body, status_code=upstream.status_code, headers=out_headers)


@router.websocket("/viser")
async def relay_viser_websocket(websocket: WebSocket) -> None:
    """Relay viser's websocket, forwarding the ``viser-v<version>`` subprotocol both ways."""
    offered = [p for p in websocket.scope.get("subprotocols", []) if p.startswith("viser-v")]
    scene = scene_of(websocket.app)
    if scene is None:
        await _refuse(websocket, offered, 1011, "the 3D view is not running")
        return
    limit = relay_limit_of(websocket.app)
    if not limit.acquire():
        await _refuse(websocket, offered, TRY_AGAIN_LATER, "too many clients")
        return
    tag = websocket.query_params.get("view")
    try:
        await _relay(
            websocket,
            scene.port,
            offered,
            tag if tag and VIEW_TAG_RE.match(tag) else None,
            idle_s=limit.idle_s,
        )
    finally:
        limit.release()


async def _refuse(websocket: WebSocket, offered: list[str], code: int, reason: str) -> None:
    # Accept first: a close before the handshake reaches the browser as a bare HTTP 403.
    await websocket.accept(subprotocol=offered[0] if offered else None)
    await websocket.close(code=code, reason=reason)


async def _relay(
    websocket: WebSocket,
    port: int,
    offered: list[str],
    tag: str | None = None,
    *,
    idle_s: float = DEFAULT_IDLE_S,
) -> None:
    try:
        upstream = await websockets.asyncio.client.connect(
            f"ws://127.0.0.1:{port}",
            additional_headers={VIEW_HEADER: tag} if tag else None,
            subprotocols=[websockets.Subprotocol(p) for p in offered] or None,
            max_size=None,
            compression=None,
            open_timeout=5,
            ping_interval=None,
        )
    except (OSError, websockets.exceptions.WebSocketException, TimeoutError):
        await _refuse(websocket, offered, 1011, "viser is not answering")
        return
    try:
        await websocket.accept(subprotocol=upstream.subprotocol)

        async def browser_to_viser() -> None:
            while True:
                message = await websocket.receive()
                if message["type"] == "websocket.disconnect":
                    return
                data = message.get("bytes")
                if data is None:
                    data = message.get("text")
                if data is not None:
                    await upstream.send(data)

        async def viser_to_browser() -> None:
            async for data in upstream:  # a browser that stops reading is dropped (ClientIdle)
                await send_within(websocket, data, idle_s)

        tasks = [asyncio.create_task(browser_to_viser()), asyncio.create_task(viser_to_browser())]
        try:
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for task in tasks:
                task.cancel()
            for task in tasks:
                with contextlib.suppress(
                    asyncio.CancelledError,
                    WebSocketDisconnect,
                    websockets.exceptions.ConnectionClosed,
                    RuntimeError,
                    ClientIdle,
                ):
                    await task
    finally:
        await upstream.close()
        if websocket.client_state == WebSocketState.CONNECTED:
            code = upstream.close_code or 1000
            with contextlib.suppress(RuntimeError, WebSocketDisconnect):
                await websocket.close(code=code if code != 1006 else 1011)
