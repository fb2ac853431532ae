"""The class: one rig shared by a queue of students and a lecturer.

- ``queue``: the state machine (slots, confirm, handover, lecturer moves; injected clock);
- ``store`` / ``sql_store``: what survives a restart (memory, or the lab database);
- ``timer``: the one thread that wakes at the next deadline;
- ``sessions``: the sessions log's CSV;
- ``classroom``: all of it wired to a running lab (built in the app's lifespan).
"""

from __future__ import annotations

from .queue import ClassQueue, QueueConfig, QueueError

__all__ = ["ClassQueue", "QueueConfig", "QueueError"]
