"""Foxglove live: the rig's samples and events on a Foxglove WebSocket server (foxglove-sdk).

Foxglove and Lichtblick connect to ``ws://<host>:<FLEXLAB_FOXGLOVE_PORT>`` (protocol
``foxglove.websocket.v1``) and see the topics of the MCAP export, with the same JSON schemas
(``server.exports.sample_json_schema`` and ``EVENT_SCHEMA``): a recorded run and the live rig
look alike there. One message per loop sample, as in the export. The SDK's server runs in
Rust, outside the interpreter lock, with a bounded queue per client (oldest dropped), so the
fan-out costs the rig one encode per sample whatever the audience; and nothing at all while
no client subscribes (``Channel.has_sinks``).
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass
from typing import Any

import foxglove
import numpy as np

from .exports import EVENT_SCHEMA, EVENTS_TOPIC, SAMPLES_TOPIC, sample_json_schema

__all__ = ["FoxgloveLive"]

log = logging.getLogger("flexlab.foxglove")


@dataclass(frozen=True)
class _Columns:
    """The two things ``sample_json_schema`` reads of a run."""

    fields: list[str]
    units: dict[str, str]


def _schema(name: str, doc: dict[str, Any]) -> foxglove.Schema:
    return foxglove.Schema(name=name, encoding="jsonschema", data=json.dumps(doc).encode())


class FoxgloveLive:
    """The Foxglove server and its two channels (see the module docstring)."""

    def __init__(self, schema: Any, *, host: str, port: int) -> None:
        names = list(schema.names)
        units = {c.name: c.unit for c in schema.columns}
        self._context = foxglove.Context()
        self.sample_schema = sample_json_schema(_Columns(names, units))  # type: ignore[arg-type]
        self._samples = foxglove.Channel(
            SAMPLES_TOPIC,
            schema=_schema("flexlab.Sample", self.sample_schema),
            message_encoding="json",
            context=self._context,
            metadata={"units": json.dumps(units)},
        )
        self._events = foxglove.Channel(
            EVENTS_TOPIC,
            schema=_schema("flexlab.Event", EVENT_SCHEMA),
            message_encoding="json",
            context=self._context,
        )
        self._template = "{" + ",".join(f"{json.dumps(n)}:%s" for n in names) + "}"
        self._t_col = schema.index["t"]
        self._server = foxglove.start_server(
            name="FlexLink Lab", host=host, port=port, context=self._context
        )
        self.port = int(self._server.port)
        self.messages = 0
        log.info("Foxglove live on ws://%s:%d", host, self.port)

    def publish_rows(self, rows: np.ndarray, first_sample: int) -> None:
        """One message per row (the pump's tap; never blocks: the SDK queues per client)."""
        if not self._samples.has_sinks():
            return
        try:
            now_ns = time.time_ns()
            t = rows[:, self._t_col]
            t_last = float(t[-1]) if np.isfinite(t[-1]) else 0.0
            finite = bool(np.isfinite(rows).all())  # the usual case: ~8 µs a row, not ~18
            for k, row in enumerate(rows.tolist()):
                if finite:
                    cells = tuple(map(repr, row))
                else:
                    cells = tuple(repr(v) if np.isfinite(v) else "null" for v in row)
                age_s = t_last - t[k] if np.isfinite(t[k]) else 0.0
                log_time = now_ns - int(max(0.0, age_s) * 1e9)  # the sample's wall time
                self._samples.log(self._template % cells, log_time=log_time)
            self.messages += rows.shape[0]
        except Exception:  # noqa: BLE001 - Foxglove is a view; the pump must go on
            log.exception("Foxglove publish failed")

    def event(self, event: dict[str, Any]) -> None:
        """A bus event as the export's ``flexlab.Event`` (time unknown to the loop: not placed)."""
        if not self._events.has_sinks():
            return
        kind = str(event.get("kind", "event"))
        detail = {k: v for k, v in event.items() if k not in ("seq", "wall_time")}
        body = {
            "kind": kind,
            "t_s": 0.0,
            "placed": False,
            "seq": -1,
            "text": " ".join([kind, *(f"{k}={v}" for k, v in detail.items() if k != "kind")])[
                :200
            ],
            "detail": json.dumps(detail),
        }
        try:
            self._events.log(body)
        except Exception:  # noqa: BLE001 - a view only
            log.exception("Foxglove event failed")

    def close(self) -> None:
        try:
            self._server.stop()
        except Exception:  # noqa: BLE001 - shutting down
            log.exception("stopping the Foxglove server failed")
