"""``flexlab edge --rig URL``: a read-only web tier fed by a rig's bus.

An edge subscribes to the rig's subjects (``server.bus.BusViewer``, the viewer's credentials
from the rig's ``GET /api/bus``) and serves, to its own viewers:

- the console (the same ``web/`` files; its ``GET /api/bus`` is the rig's, so the pages read
  the bus themselves);
- ``WS /api/stream`` from the bus's sample frames (the rig's frames, re-fanned here);
- its own viser scene, drawn from the compact pose on ``scene`` (the mode shapes computed once
  from the rig's model), with the 3D view's routes (``/viser``, ``/api/viz``);
- every other ``/api/...`` request (and ``/openapi.json``) proxied to the rig, headers and
  body as sent: commands stay on the rig's authenticated API.

Run several behind any HTTP load balancer; none of them costs the rig more than one
subscriber.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from fastapi import FastAPI, Query, Request, WebSocket
from fastapi.responses import Response
from fastapi.staticfiles import StaticFiles

from controlcore.model import FlexLinkModel
from controlcore.params import FlexLinkParams

from . import viz
from .bus import BusViewer
from .stream import StreamHub

__all__ = ["create_edge_app", "EdgeFeed"]

log = logging.getLogger("flexlab.edge")

_HOP_HEADERS = {"host", "content-length", "connection", "keep-alive", "transfer-encoding",
                "upgrade", "accept-encoding"}  # fmt: skip


class EdgeFeed:
    """The bus → this edge's stream hub and scene."""

    def __init__(self, info: dict[str, Any], hub: StreamHub, scene: Any | None) -> None:
        self.hub = hub
        self.scene = scene
        self.viewer = BusViewer(info, on_message=self._on_message, keep=16)

    def _on_message(self, stream: str, msg: dict[str, Any]) -> None:
        if stream == "samples":
            rows = np.array(
                [[np.nan if v is None else v for v in r] for r in msg["samples"]], dtype=float
            )
            self.hub.publish(rows, int(msg["first_sample"]))
        elif stream == "scene" and self.scene is not None:
            sample = {"t": msg["t"], "hub_angle": msg["theta"], "reference": msg["theta_ref"]}
            sample.update({f"q_{i}": q for i, q in enumerate(msg["q"])})
            self.scene.update(sample)

    async def start(self) -> None:
        await self.viewer.connect()
        await self.viewer.ask_snapshot()

    async def close(self) -> None:
        await self.viewer.close()


def _model(view: dict[str, Any]) -> FlexLinkModel:
    """The rig's design model from its ``GET /api/model`` (what its own scene draws)."""
    design = view.get("design_model", {})
    return FlexLinkModel(
        FlexLinkParams.from_dict(view["params"]),
        int(design.get("n_modes", 3)),
        variant=design.get("variant", "coupled"),
    )


def create_edge_app(
    rig_url: str,
    *,
    scene: bool = True,
    viser_host: str = "127.0.0.1",
    viser_port: int = 0,
    web_dir: Path | None = None,
) -> FastAPI:
    """The edge's app (see the module docstring)."""
    rig_url = rig_url.rstrip("/")

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        client = httpx.AsyncClient(base_url=rig_url, timeout=30.0)
        feed: EdgeFeed | None = None
        hub: StreamHub | None = None
        beam: viz.BeamScene | None = None
        try:
            info = (await client.get("/api/bus")).raise_for_status().json()
            schema = (await client.get("/api/schema")).raise_for_status().json()
            hub = StreamHub([c["name"] for c in schema["columns"]])
            hub.bind(asyncio.get_running_loop())
            if scene:
                view = (await client.get("/api/model")).raise_for_status().json()
                beam = await asyncio.to_thread(
                    viz.BeamScene, _model(view), host=viser_host, port=viser_port
                )
            viz.attach_scene(app, beam)
            feed = EdgeFeed(info, hub, beam)
            await feed.start()
            app.state.edge = {"client": client, "hub": hub, "info": info, "feed": feed}
            log.info("edge of %s ready", rig_url)
            yield
        finally:
            if feed is not None:
                await feed.close()
            if hub is not None:
                await hub.close_all()
            if beam is not None:
                await asyncio.to_thread(beam.close)
            await client.aclose()

    # No OpenAPI document of its own: /openapi.json is the rig's (the console reads it).
    app = FastAPI(title="FlexLink Lab edge", lifespan=lifespan, docs_url=None, redoc_url=None,
                  openapi_url=None)  # fmt: skip

    @app.get("/api/bus")
    async def bus(request: Request) -> dict[str, Any]:
        """The rig's bus, as the rig says (the console connects to it itself)."""
        edge = request.app.state.edge
        counts = edge["feed"].viewer.counts
        return {**edge["info"], "edge": {"rig": rig_url, "lost": dict(counts.lost),
                                         "malformed": dict(counts.malformed)}}  # fmt: skip

    @app.websocket("/api/stream")
    async def stream(
        websocket: WebSocket, decimate: int = Query(1, ge=1, le=1000)
    ) -> None:
        await websocket.app.state.edge["hub"].serve(websocket, decimate)

    app.include_router(viz.router)

    @app.api_route("/openapi.json", methods=["GET"], include_in_schema=False)
    @app.api_route(
        "/api/{path:path}", methods=["GET", "POST", "PUT", "PATCH", "DELETE"],
        include_in_schema=False,
    )  # fmt: skip
    async def proxy(request: Request) -> Response:
        """Everything else to the rig, as sent (its answer as it came)."""
        client: httpx.AsyncClient = request.app.state.edge["client"]
        headers = {k: v for k, v in request.headers.items() if k.lower() not in _HOP_HEADERS}
        try:
            r = await client.request(
                request.method,
                request.url.path,
                params=request.query_params,
                content=await request.body(),
                headers=headers,
            )
        except httpx.TransportError as exc:
            return Response(
                content=f'{{"code": "rig_unreachable", "message": "{type(exc).__name__}", '
                '"field": null}',
                status_code=502,
                media_type="application/json",
            )
        out = {k: v for k, v in r.headers.items() if k.lower() not in _HOP_HEADERS
               and k.lower() != "content-encoding"}  # fmt: skip
        return Response(content=r.content, status_code=r.status_code, headers=out)

    root = web_dir or Path(__file__).resolve().parent.parent / "web"
    if root.is_dir():
        app.mount("/", StaticFiles(directory=root, html=True), name="web")
    return app
