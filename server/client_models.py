"""The response models ``server.client`` returns: plain pydantic, no numerics.

Mirrors of the server's response models (``server.schemas``) with only the fields a script
reads; every other key the server sends is kept too (``extra="allow"``). Kept apart from
``server.schemas`` because that module builds the request models from ``controlcore``, which
needs numpy and scipy: a script that only talks HTTP should not.
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict

__all__ = [
    "HealthOut",
    "StateOut",
    "ControllerInfo",
    "ControllerOut",
    "LeaseOut",
    "LeaseInfo",
    "RunOut",
    "ModeOut",
    "ModelOut",
    "RunMeta",
    "SimulateOut",
]


class _Out(BaseModel):
    model_config = ConfigDict(extra="allow")


class HealthOut(_Out):
    status: str
    version: str
    backend: str
    mode: str
    reason: str = ""
    loop_alive: bool = True
    uptime_s: float


class StateOut(_Out):
    mode: str
    reason: str = ""
    loop_alive: bool = True
    sample: dict[str, float | None] | None = None
    sample_seq: int | None = None
    controller: dict[str, Any]
    reference: dict[str, Any]
    timing: dict[str, Any]
    run: dict[str, Any]
    recording: dict[str, Any] = {}
    transitions: list[dict[str, Any]]
    backend: dict[str, Any]
    lease: dict[str, Any] | None = None
    stream: dict[str, int]
    clock: dict[str, float | None]


class ControllerInfo(_Out):
    name: str
    description: str
    gains_schema: dict[str, Any]
    defaults: dict[str, Any]


class ControllerOut(_Out):
    name: str
    gains: dict[str, Any]


class LeaseOut(_Out):
    token: str
    holder: str
    ttl_s: float
    expires_in_s: float


class LeaseInfo(_Out):
    held: bool
    holder: str | None = None
    expires_in_s: float | None = None
    ttl_s: float


class RunOut(_Out):
    mode: str
    run_id: int | None = None
    loop_run: dict[str, Any] = {}


class ModeOut(_Out):
    mode: str
    reason: str = ""


class ModelOut(_Out):
    backend: str
    editable: bool
    params: dict[str, Any]
    design_model: dict[str, Any]


class RunMeta(_Out):
    id: int
    status: str
    started_at: float
    ended_at: float | None = None
    n_samples: int | None = None
    controller: dict[str, Any] | None = None
    reference: dict[str, Any] | None = None
    metrics: dict[str, Any] | None = None


class SimulateOut(_Out):
    duration_s: float
    rate_hz: float
    decimate: int
    fields: list[str]
    signals: dict[str, list[float | None]]
    units: dict[str, str] = {}
    mode: str
    reason: str
    transitions: list[dict[str, Any]]
    metrics: dict[str, Any]
    controller: dict[str, Any]
    reference: dict[str, Any]
    model: dict[str, Any]
    wall_time_s: float
