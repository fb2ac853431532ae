"""``with_classroom(app)``: add the class queue to an app built by ``server.main.create_app``
that does not wire it itself yet (its router, and a Classroom opened in its lifespan).

Once the server's own lifespan builds the Classroom (``app.state.classroom``) and
``server.api`` lists the queue router, this is a no-op.
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI
from starlette.routing import Mount

from .classroom import Classroom
from .settings import ClassSettings

__all__ = ["with_classroom"]


def _has_route(app: FastAPI, path: str) -> bool:
    return any(getattr(r, "path", None) == path for r in app.router.routes)


def with_classroom(app: FastAPI, settings: ClassSettings | None = None) -> FastAPI:
    if not _has_route(app, "/api/queue"):
        from ..api.queue import router

        app.include_router(router)
        # The console's static mount at "/" matches every path: keep it last.
        mounts = [r for r in app.router.routes if isinstance(r, Mount) and r.path == ""]
        for m in mounts:
            app.router.routes.remove(m)
            app.router.routes.append(m)
        app.openapi_schema = None
    inner = app.router.lifespan_context

    @asynccontextmanager
    async def lifespan(a: Any) -> AsyncIterator[Any]:
        async with inner(a) as state:
            room = getattr(a.state, "classroom", None)
            if room is not None:  # the server wires it already
                yield state
                return
            room = Classroom(a.state.lab, settings)
            room.start()
            a.state.classroom = room
            try:
                yield state
            finally:
                room.close()

    app.router.lifespan_context = lifespan
    return app
