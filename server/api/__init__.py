"""The REST and websocket routers, one module per resource; ``routers`` lists them all."""

from __future__ import annotations

from fastapi import APIRouter

from . import (
    controller,
    exports,
    health,
    lease,
    model,
    queue,
    reference,
    robustness,
    run,
    runs,
    schema,
    simulate,
    state,
    stream,
)

__all__ = ["routers"]

routers: tuple[APIRouter, ...] = (
    health.router,
    state.router,
    schema.router,
    controller.router,
    robustness.router,  # GET /api/controller/robustness (family scan)
    reference.router,
    run.router,
    model.router,
    exports.router,  # before runs: /api/runs/compare is not a run id
    runs.router,
    simulate.router,
    lease.router,
    queue.router,
    stream.router,
)
