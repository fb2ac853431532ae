"""The FastAPI application: ``create_app(settings)`` builds it, ``run_server`` serves it.

The lifespan builds the :class:`~server.lab.Lab` (backend, control thread, recorder, stream,
lease, 3D scene) before the first request is accepted and closes it when uvicorn stops, which
always stops a run, writes the safe command and deactivates the backend.
"""

from __future__ import annotations

import asyncio
import logging
import socket
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

import fastapi_offline
import uvicorn
from fastapi import FastAPI, Request
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles

from . import viz
from .api import routers
from .api.bus import router as bus_router
from .api.identify import router as identify_router
from .api.maps import router as maps_router
from .api.replay import router as replay_router
from .bus import Bus, start_lab_bus
from .classroom.classroom import Classroom
from .config import Settings
from .errors import BodyLimitMiddleware, install_error_handlers
from .hosts import HostCheckMiddleware, allowed_names, public_urls
from .lab import SOFTWARE_VERSION, Lab
from .schemas import union_tags
from .ws_idle import ping_settings

__all__ = ["create_app", "run_server", "bind_socket"]

log = logging.getLogger("flexlab.server")

DESCRIPTION = """
The lab server of FlexLink Lab: one process owns the rig (hardware or simulated) and its 1 kHz
control loop; this API chooses controllers, gains and references, runs and records experiments,
and streams the live signals.

**Units**: SI everywhere — angles [rad], rates [rad/s], deflections [m], torques [N m],
times [s], strains dimensionless.

**Access**: anyone may read and may `POST /api/estop` — from any origin, by design: stopping
the rig never depends on a lease, a token or the page it comes from. The rig core has its own
E-STOP door as well, which bypasses this web server entirely (its requests, locks and
database): `GET /api/health` names it as `estop.http`; `POST` there, no token, any origin.
Every other change needs the operator lease: `POST /api/lease` with `{"name": ...}` returns a
token; send `Authorization: Bearer <token>` and renew it with `POST /api/lease/heartbeat`
before `ttl_s`.
A class shares the rig through the queue: `POST /api/queue {"name"}` returns your token; when
your turn comes confirm with `POST /api/queue/confirm`; `POST /api/lease` on a held rig answers
409 pointing at `/api/queue`.

**Errors**: `{"code", "message", "field"}` — 400 `bad_host` (a Host header this server does not
go by), 401/403 lease, 404 unknown run or name, 409 wrong mode or lease held, 413 body too
large, 422 invalid value (naming the field; `over_budget` for the data budget), 503
`loop_down` (the control loop died: Reset restarts it) or `busy`, 507 `insufficient_storage`
(the run cannot be recorded; the rig stays idle).

**Live stream**: `WS /api/stream?decimate=N` sends JSON frames
`{"seq", "first_sample", "decimate", "fields", "samples": [[...], ...]}` at 50 frames/s by
default; a jump in `seq` is a frame dropped for a slow connection, `first_sample` is the loop
sequence number of the first row.
"""


def create_app(settings: Settings | None = None) -> FastAPI:
    """The app for ``settings`` (default: from the environment, ``FLEXLAB_*``)."""
    settings = settings if settings is not None else Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        # Built in the event loop's own thread on purpose: a loop process pinned to its own
        # CPU pins the calling thread to the others, and every thread started later inherits
        # that (uvicorn's worker threads, the pump, viser, the simulation worker).
        lab = Lab(settings)
        room: Classroom | None = None
        bus: Bus | None = None
        try:
            lab.start()
            lab.stream.bind(asyncio.get_running_loop())
            app.state.lab = lab
            room = Classroom(lab)  # the class queue: its database, slot timer, run hook
            room.start()
            app.state.classroom = room
            # The NATS bus (server.bus): the pump publishes each frame on it once.
            bus = await asyncio.to_thread(start_lab_bus, settings, lab, room)
            app.state.bus = bus
            # Built here, not by the first GET /openapi.json inside a request (it held the
            # event loop for seconds on a loaded machine: heartbeats missed their TTL).
            await asyncio.to_thread(app.openapi)
            if settings.viser:
                viz.attach_scene(
                    app,
                    lab.scene,
                    max_relay_clients=settings.viser_max_clients,
                    idle_s=settings.ws_idle_s,
                )
            log.info("lab ready: backend %s at %g Hz", settings.backend, settings.rate_hz)
            yield
        finally:
            if room is not None:
                await asyncio.to_thread(room.close)
            await lab.stream.close_all()
            if bus is not None:  # before the lab: its state is read until the bus stops
                await asyncio.to_thread(bus.close)
            await asyncio.to_thread(lab.close)

    app = FastAPI(
        title="FlexLink Lab",
        version=SOFTWARE_VERSION,
        description=DESCRIPTION,
        lifespan=lifespan,
        docs_url=None,
        redoc_url=None,
    )
    install_error_handlers(app, union_tags=union_tags())
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.max_body_bytes)
    app.add_middleware(
        HostCheckMiddleware, names=allowed_names(settings.host, settings.allowed_hosts)
    )
    _install_offline_docs(app)
    for router in routers:
        app.include_router(router)
    app.include_router(replay_router)  # replay of recorded runs (server/api/replay.py)
    app.include_router(bus_router)  # where the NATS bus is (server/api/bus.py)
    app.include_router(identify_router)  # identification jobs (server/api/identify.py)
    app.include_router(maps_router)  # gain-map jobs (server/api/maps.py)
    if settings.viser:
        app.include_router(viz.router)
    web_dir = settings.resolved_web_dir()
    if web_dir.is_dir():
        app.mount("/", StaticFiles(directory=web_dir, html=True), name="web")
    return app


_DOCS_ASSETS = "/docs-assets"


def _install_offline_docs(app: FastAPI) -> None:
    """``/docs`` (Swagger UI) and ``/redoc`` from assets shipped by the ``fastapi-offline``
    package, so both work on a lab network with no Internet (FastAPI's default is a CDN)."""
    static = Path(fastapi_offline.__file__).parent / "static"
    app.mount(_DOCS_ASSETS, StaticFiles(directory=static), name="docs-assets")

    @app.get("/docs", include_in_schema=False)
    async def swagger_ui(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "")
        return get_swagger_ui_html(
            openapi_url=f"{root}{app.openapi_url}",
            title=f"{app.title} - API",
            swagger_js_url=f"{root}{_DOCS_ASSETS}/swagger-ui-bundle.js",
            swagger_css_url=f"{root}{_DOCS_ASSETS}/swagger-ui.css",
            swagger_favicon_url=f"{root}{_DOCS_ASSETS}/favicon.png",
        )

    @app.get("/redoc", include_in_schema=False)
    async def redoc(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "")
        return get_redoc_html(
            openapi_url=f"{root}{app.openapi_url}",
            title=f"{app.title} - ReDoc",
            redoc_js_url=f"{root}{_DOCS_ASSETS}/redoc.standalone.js",
            redoc_favicon_url=f"{root}{_DOCS_ASSETS}/favicon.png",
            with_google_fonts=False,
        )


def bind_socket(host: str, port: int) -> socket.socket:
    """A listening TCP socket on host:port (IPv6 when the host is an IPv6 address)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((host.strip("[]"), port))
    sock.listen(2048)
    sock.set_inheritable(True)
    return sock


def limit_send_buffer(sock: socket.socket, nbytes: int) -> None:
    """Cap the kernel send buffer; connections accepted from ``sock`` inherit it (Linux).

    Left to itself Linux grows a connection's send buffer to 4 MB — ~10 s of stream frames
    that a stalled client would get late before its queue here starts dropping. Capped, a slow
    client drops frames within a fraction of a second and stays close to live.
    """
    if nbytes > 0:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, nbytes)


def run_server(settings: Settings, *, sockets: list[socket.socket] | None = None) -> None:
    """Serve the app with uvicorn until interrupted (what ``flexlab serve`` calls).

    ``sockets``: already-listening sockets to serve on instead of binding host:port (tests and
    benchmarks pass one bound to port 0, so the port is known before the server starts).
    """
    config = uvicorn.Config(
        create_app(settings),
        host=settings.host,
        port=settings.port,
        log_level=settings.log_level,
        lifespan="on",
        ws_per_message_deflate=False,  # frames are compressed per client: too costly at 50 Hz
        **ping_settings(settings.ws_idle_s),  # clients that answer no ping are closed
        timeout_graceful_shutdown=5,
    )
    if sockets is None:
        sockets = [bind_socket(settings.host, settings.port)]
    for sock in sockets:
        limit_send_buffer(sock, settings.send_buffer_bytes)
        host, port = sock.getsockname()[:2]
        logging.getLogger("uvicorn.error").info(
            "FlexLink Lab on %s (API docs at /docs)", " and ".join(public_urls(host, port))
        )
    server = uvicorn.Server(config)
    try:
        server.run(sockets=sockets)
    except KeyboardInterrupt:  # uvicorn re-raises Ctrl-C after its graceful shutdown
        pass
    if getattr(server, "started", True) is False:
        raise OSError(f"the server did not start on {settings.host}:{settings.port}")
