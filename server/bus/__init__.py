"""The bus room: the rig publishes each frame once to NATS; viewers fan out from there.

    subjects.Subjects       ``flexlab.<rig_id>.samples|state|events|scene`` (+ ``snapshot``)
    embedded.EmbeddedNats   the nats-server child process (users, ports, restarts)
    publisher.BusPublisher  the rig core's publisher thread (never blocks the pump)
    messages                the JSON shapes and their checks
    subscriber.BusViewer    a checking, subscribe-only viewer (edges, tests, benchmarks)
    room.Bus                all of it for one server (``GET /api/bus``)

May import: server.stream (the frame encoding), server.foxglove_live (Foxglove live).
"""

from __future__ import annotations

from .embedded import EmbeddedNats, find_nats_server
from .messages import MalformedMessage, check
from .publisher import BusPublisher
from .room import Bus, start_lab_bus
from .subjects import Subjects
from .subscriber import BusViewer

__all__ = [
    "Bus", "BusPublisher", "BusViewer", "EmbeddedNats", "MalformedMessage", "Subjects",
    "check", "find_nats_server", "start_lab_bus",
]  # fmt: skip
