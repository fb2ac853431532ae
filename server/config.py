"""Server settings: one pydantic-settings class, environment prefix ``FLEXLAB_``.

Every field can be set from the environment (``FLEXLAB_PORT=8001``,
``FLEXLAB_BACKEND_OPTIONS='{"port": "/dev/ttyACM0"}'``) or passed to ``Settings(...)``.
Unsafe combinations are refused when the settings are built, i.e. before anything binds a
socket: a non-loopback ``host`` needs a ``lecturer_token`` (someone must be able to revoke an
operator lease in a shared room).

This class is the one definition of every default: ``flexlab serve`` passes only the flags
given on its command line, so the precedence is flag > environment > default.
"""

from __future__ import annotations

import dataclasses
import ipaddress
import math
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, SecretStr, ValidationInfo, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

import hw
from controlcore.safety import SafetyLimits

__all__ = ["Settings", "is_loopback"]


def is_loopback(host: str) -> bool:
    """True for ``localhost`` and loopback addresses (127.0.0.0/8, ::1)."""
    if host.strip().lower() in ("localhost", "localhost.localdomain"):
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


class Settings(BaseSettings):
    """Everything the server process needs to know at start."""

    model_config = SettingsConfigDict(
        env_prefix="FLEXLAB_", extra="ignore", validate_default=True, frozen=True
    )

    host: str = Field("127.0.0.1", description="Address uvicorn binds to.")
    port: int = Field(8000, ge=0, le=65535, description="HTTP port (0: any free port).")
    backend: str = Field("sim", description="Which rig backend to drive (hw.backend_kinds()).")
    backend_options: dict[str, Any] = Field(
        default_factory=dict,
        description="Keyword options for hw.make_backend (JSON in the environment).",
    )
    data_dir: Path = Field(Path("data/runs"), description="Where runs are recorded.")
    data_max_bytes: int | None = Field(
        None,
        ge=0,
        description="[B] disk budget of the data directory: a run whose recording could take "
        "it over the budget is refused (422, field duration_s). None: no budget beyond the "
        "free disk space.",
    )
    run_max_s: float = Field(
        600.0,
        gt=0.0,
        le=86_400.0,
        description="[s] longest run accepted; a run started without a duration stops by "
        "itself after this long.",
    )
    allowed_hosts: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="Extra names the Host header may carry (comma-separated in the "
        "environment; '*.example.org' allowed). Always accepted: IP literals, localhost, this "
        "machine's name and the bound host.",
    )
    lecturer_token: SecretStr | None = Field(
        None, description="Token that may revoke any operator lease (required off loopback)."
    )
    lease_ttl_s: float = Field(
        10.0, gt=0.5, le=3600.0, description="[s] a lease expires this long after a heartbeat."
    )
    rate_hz: float = Field(1000.0, gt=0.0, le=10_000.0, description="[Hz] control loop rate.")
    loop_runner: Literal["process", "thread"] = Field(
        "process",
        description="Where the control loop runs: its own process (no other Python thread can "
        "delay it) or a thread of the server process.",
    )
    loop_spin_s: float | None = Field(
        None,
        ge=0.0,
        le=0.01,
        description="[s] spin this long before each deadline instead of sleeping (default: "
        "0.3 ms in a loop process, 0 in a thread)",
    )
    loop_isolate_cpu: bool = Field(
        True,
        description="Give the loop process the last CPU (pinned, raised priority where allowed) "
        "and keep the server's threads on the others (needs >= 2 CPUs).",
    )
    loop_limits: dict[str, float] = Field(
        default_factory=dict,
        description="Overrides of the supervisor's SafetyLimits (JSON in the environment), "
        'e.g. {"max_stall_s": 0.005} (one cycle this late while running → FAULT; the default '
        "is 5 ms) or max_overruns_per_second. Sim backend only.",
    )
    ring_seconds: float = Field(
        120.0, gt=1.0, le=3600.0, description="[s] history kept in the loop's ring buffer."
    )
    estop_port: int = Field(
        0,
        ge=0,
        le=65535,
        description="Port of the rig core's own E-STOP listener (POST /estop, no token), bound "
        "on the same host as the server; 0: any free port. GET /api/health names its URL "
        "(estop.http). Process loop runner only.",
    )
    viser: bool = Field(True, description="Start the 3D viser scene.")
    viser_host: str = Field("127.0.0.1", description="Address the viser server binds to.")
    viser_port: int = Field(8081, ge=0, le=65535, description="Port of the viser server.")
    viser_max_clients: int = Field(
        128, ge=1, le=10_000, description="3D viewers relayed at /viser (more: closed 1013)."
    )
    max_body_bytes: int = Field(
        64 * 1024, ge=1024, le=16 * 1024 * 1024, description="[B] larger bodies get 413."
    )
    stream_hz: float = Field(
        50.0, ge=30.0, le=200.0, description="[Hz] frames per second sent to stream clients."
    )
    stream_queue_frames: int = Field(
        16, ge=1, le=1024, description="Frames buffered per client before its oldest is dropped."
    )
    send_buffer_bytes: int = Field(
        128 * 1024,
        ge=0,
        le=64 * 1024 * 1024,
        description="[B] kernel send buffer per connection (0: the OS default, which grows to "
        "MBs: seconds of stale frames for a stalled stream client before any is dropped)",
    )
    stream_max_clients: int = Field(200, ge=1, le=10_000, description="Stream client cap.")
    ws_idle_s: float = Field(
        10.0,
        ge=1.0,
        le=3600.0,
        description="[s] a websocket client (stream, 3D view) that takes no message or answers "
        "no ping for this long is disconnected and its slot freed.",
    )
    scene_hz: float = Field(30.0, gt=0.0, le=120.0, description="[Hz] 3D scene update rate.")
    scene_process: bool = Field(
        False,
        description="Run the 3D scene in its own process (server.viz.SceneProcess), reading "
        "the loop's shared ring itself: viser encodes and sends every frame once per viewer, "
        "and in its own process that work runs under the child's GIL, not the server's (a "
        "class of viewers no longer slows /api/state). Needs the process loop runner; "
        "otherwise, or if the child cannot start, the scene runs in the server (logged).",
    )
    simulate_max_duration_s: float = Field(
        30.0, gt=0.0, le=600.0, description="[s] longest virtual-time experiment accepted."
    )
    simulate_timeout_s: float = Field(
        60.0, gt=0.0, le=3600.0, description="[s] wall-clock budget of one simulation."
    )
    simulate_prewarm: bool = Field(
        True, description="Start the simulation worker process with the server."
    )
    simulate_in_process: bool = Field(
        False,
        description="Run /api/simulate in the server process instead of a worker process "
        "(the worker keeps the simulation off the control thread's interpreter lock).",
    )
    switch_interval_s: float = Field(
        0.0005,
        ge=1e-5,
        le=0.1,
        description="[s] the server's interpreter lock switch interval (Python's default 5 ms "
        "would let any busy thread delay a request, or a loop thread in this process, 5 ms "
        "per turn)",
    )
    bus: bool = Field(
        True,
        description="Publish the live data on a NATS bus (samples, state, events, scene): an "
        "embedded nats-server (started and stopped with this server) unless nats_url is set.",
    )
    rig_id: str = Field(
        "default",
        min_length=1,
        max_length=64,
        description="This rig's name (as in the class database): the bus subjects are "
        "flexlab.<rig_id>.samples and so on, with characters other than letters, digits, '-' "
        "and '_' replaced by '_'.",
    )
    nats_url: str | None = Field(
        None,
        description="An existing NATS server for the rig core to publish on, e.g. "
        "nats://rig:secret@nats.lab:4222 (its user must publish on flexlab.<rig_id>.>); "
        "None: start an embedded one on this server's host.",
    )
    nats_ws_url: str | None = Field(
        None, description="With nats_url: the websocket URL browsers connect to."
    )
    nats_viewer_user: str | None = Field(
        None, description="With nats_url: the subscribe-only user GET /api/bus hands out."
    )
    nats_viewer_password: str | None = Field(None, description="Its password (public).")
    bus_queue_frames: int = Field(
        64, ge=1, le=4096, description="Frames waiting for the bus before the oldest is dropped."
    )
    foxglove_port: int | None = Field(
        None,
        ge=0,
        le=65535,
        description="Serve the samples and events to Foxglove/Lichtblick on this websocket "
        "port (foxglove-sdk; 0: any free port); None: off.",
    )
    foxglove_host: str = Field("127.0.0.1", description="Address the Foxglove server binds to.")
    web_dir: Path | None = Field(
        None, description="Static console directory served at / (default: the repo's web/)."
    )
    log_level: Literal["critical", "error", "warning", "info", "debug"] = "info"

    @field_validator("host", "viser_host")
    @classmethod
    def _host_not_empty(cls, v: str) -> str:
        if not v.strip():
            raise ValueError("must not be empty")
        return v.strip()

    @field_validator("backend")
    @classmethod
    def _known_backend(cls, v: str) -> str:
        kinds = hw.backend_kinds()
        if v not in kinds:
            raise ValueError(f"unknown backend {v!r}; choose from {', '.join(kinds)}")
        return v

    @field_validator("loop_limits")
    @classmethod
    def _known_limits(cls, v: dict[str, float]) -> dict[str, float]:
        known = {f.name for f in dataclasses.fields(SafetyLimits)} - {"torque_limit_nm"}
        unknown = sorted(set(v) - known)
        if unknown:
            raise ValueError(f"unknown limit(s) {unknown}; choose from {sorted(known)}")
        bad = sorted(k for k, x in v.items() if not (math.isfinite(x) and x > 0))
        if bad:
            raise ValueError(f"limit(s) {bad} must be finite and > 0")
        return v

    @field_validator("allowed_hosts", mode="before")
    @classmethod
    def _split_hosts(cls, v: Any) -> Any:
        if isinstance(v, str):
            return [h.strip().lower() for h in v.split(",") if h.strip()]
        return v

    # A field validator (not a model validator), so the error names the field; ``host`` is
    # declared before it, so it is in ``info.data``.
    @field_validator("lecturer_token")
    @classmethod
    def _lecturer_needed_off_loopback(
        cls, v: SecretStr | None, info: ValidationInfo
    ) -> SecretStr | None:
        token = v.get_secret_value() if v is not None else ""
        host = info.data.get("host", "127.0.0.1")
        if not is_loopback(host) and not token:
            raise ValueError(
                f"host {host!r} is not a loopback address: set FLEXLAB_LECTURER_TOKEN "
                "(or --lecturer-token) so a lecturer can revoke the operator lease"
            )
        if token and len(token) < 8:
            raise ValueError("must be at least 8 characters")
        return v

    def resolved_web_dir(self) -> Path:
        """The static console directory (may not exist)."""
        if self.web_dir is not None:
            return self.web_dir
        return Path(__file__).resolve().parent.parent / "web"
