"""The bus room: where the rig's bus is and who publishes on it.

``Bus.start(settings, ...)`` starts the embedded nats-server (unless ``nats_url`` names an
existing one) and the rig core's publisher; ``describe()`` is ``GET /api/bus``; ``close()``
stops both with the server.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any
from urllib.parse import urlsplit, urlunsplit

import numpy as np

from ..foxglove_live import FoxgloveLive
from .embedded import EmbeddedNats
from .publisher import BusPublisher, SceneLayout
from .subjects import Subjects, subject_token

__all__ = ["Bus", "start_lab_bus"]

log = logging.getLogger("flexlab.bus")


def _strip_credentials(url: str) -> tuple[str, str | None, str | None]:
    """``nats://u:p@host:4222`` → (``nats://host:4222``, u, p)."""
    parts = urlsplit(url)
    if parts.username is None:
        return url, None, None
    netloc = parts.hostname or ""
    if parts.port:
        netloc = f"{netloc}:{parts.port}"
    return urlunsplit(parts._replace(netloc=netloc)), parts.username, parts.password


class Bus:
    """The embedded (or external) NATS server and the publisher (see the module docstring)."""

    def __init__(
        self,
        *,
        rig_id: str,
        url: str,
        ws_url: str | None,
        viewer: dict[str, str] | None,
        publisher: BusPublisher,
        embedded: EmbeddedNats | None,
    ) -> None:
        self.rig_id = rig_id
        self.url = url
        self.ws_url = ws_url
        self.viewer = viewer
        self.publisher = publisher
        self.embedded = embedded
        self.extras: dict[str, Any] = {}  # e.g. {"foxglove_port": 8765}
        self.foxglove: FoxgloveLive | None = None

    @classmethod
    def start(
        cls,
        settings: Any,
        *,
        schema: Any,
        arm_m: float,
        state_source: Callable[[], dict[str, Any]],
        queue_source: Callable[[], tuple[int, dict[str, Any]]] | None = None,
    ) -> Bus:
        subjects = Subjects.of(subject_token(settings.rig_id))
        embedded: EmbeddedNats | None = None
        if settings.nats_url:
            url, user, password = _strip_credentials(settings.nats_url)
            ws_url = settings.nats_ws_url
            viewer = (
                {"user": settings.nats_viewer_user, "password": settings.nats_viewer_password}
                if settings.nats_viewer_user
                else None
            )
        else:
            host = "127.0.0.1" if settings.host in ("localhost",) else settings.host
            embedded = EmbeddedNats(None, subjects, host=host)
            embedded.start()
            url, ws_url = embedded.url, embedded.ws_url
            u = embedded.users
            user, password = u.rig_user, u.rig_password
            viewer = {"user": u.viewer_user, "password": u.viewer_password}
        publisher = BusPublisher(
            url,
            user=user,
            password=password,
            subjects=subjects,
            fields=list(schema.names),
            schema_json=schema.to_json(),
            scene=SceneLayout.of(schema, arm_m),
            state_source=state_source,
            queue_source=queue_source,
            scene_hz=settings.scene_hz,
            queue_frames=settings.bus_queue_frames,
        )
        try:
            publisher.start()
        except Exception:
            if embedded is not None:
                embedded.stop()
            raise
        return cls(rig_id=subject_token(settings.rig_id), url=url, ws_url=ws_url, viewer=viewer,
                   publisher=publisher, embedded=embedded)  # fmt: skip

    def publish_rows(self, rows: np.ndarray, first_sample: int) -> None:
        """The pump's tap: one frame onto the bus (never blocks)."""
        self.publisher.publish_rows(rows, first_sample)

    def describe(self, host: str | None = None) -> dict[str, Any]:
        """``GET /api/bus``: where the bus is, its subjects, the viewer's credentials.

        ``host``: the name the client reached this server by; an embedded bus on a wildcard
        address is then announced under that name (not 127.0.0.1) so that a browser on
        another machine reaches it.
        """
        url, ws_url = self.url, self.ws_url
        if host and self.embedded is not None and self.embedded.host in ("0.0.0.0", "::"):
            url = f"nats://{host}:{self.embedded.port}"
            ws_url = f"ws://{host}:{self.embedded.ws_port}"
        out: dict[str, Any] = {
            "url": url,
            "ws_url": ws_url,
            "rig_id": self.rig_id,
            "subjects": self.publisher.subjects.to_dict(),
            "viewer": self.viewer,
            "embedded": self.embedded is not None,
            "stats": self.publisher.stats.to_dict(),
            **self.extras,
        }
        if self.embedded is not None:
            out["server_pid"] = self.embedded.pid
            out["server_restarts"] = self.embedded.restarts
        return out

    def close(self) -> None:
        self.publisher.close()
        if self.foxglove is not None:
            self.foxglove.close()
        if self.embedded is not None:
            self.embedded.stop()


def start_lab_bus(settings: Any, lab: Any, classroom: Any = None) -> Bus | None:
    """The bus of a started lab (None when off, or when it cannot start: logged, and the
    lab runs on without it), tapped into the lab's pump."""
    if not settings.bus:
        return None
    params = lab.loop.model.params
    queue = getattr(classroom, "queue", None)

    def queue_source() -> tuple[int, dict[str, Any]]:
        return int(queue.version), queue.snapshot(None)

    def state_source() -> dict[str, Any]:
        """What ``GET /api/state`` answers (the lab's state and the storage's)."""
        out = lab.state()
        if classroom is not None:
            out["storage"] = classroom.storage()
        return out

    try:
        bus = Bus.start(
            settings,
            schema=lab.schema,
            arm_m=float(params.hub_radius + params.beam_length),
            state_source=state_source,
            queue_source=queue_source if queue is not None else None,
        )
    except Exception:  # noqa: BLE001 - the rig and its API do not need the bus
        log.exception("the bus did not start; the console falls back to /api/stream")
        return None
    lab.pump.taps.append(bus.publish_rows)
    if settings.foxglove_port is not None:
        try:
            fox = FoxgloveLive(lab.schema, host=settings.foxglove_host, port=settings.foxglove_port)
        except Exception:  # noqa: BLE001 - a view; the rig runs on without it
            log.exception("the Foxglove server did not start")
        else:
            bus.foxglove = fox
            bus.extras["foxglove_port"] = fox.port
            bus.publisher.event_listeners.append(fox.event)
            lab.pump.taps.append(fox.publish_rows)
    return bus
