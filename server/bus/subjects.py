"""The bus's subject names for one rig: ``flexlab.<rig_id>.samples|state|events|scene``.

``snapshot`` is not a stream: a viewer sends a request there and the rig core answers with
the last value of every stream (the late joiner's first state, scene and recent events).
"""

from __future__ import annotations

import re
from dataclasses import asdict, dataclass

__all__ = ["Subjects", "RIG_ID_PATTERN", "PUBLIC_STREAMS", "subject_token"]

#: A rig id is one NATS subject token: no dots, spaces or wildcards.
RIG_ID_PATTERN = r"^[A-Za-z0-9_-]{1,64}$"
PUBLIC_STREAMS = ("samples", "state", "events", "scene")


def subject_token(rig_id: str) -> str:
    """A rig's name as one subject token: other characters than [A-Za-z0-9_-] become '_'."""
    token = re.sub(r"[^A-Za-z0-9_-]", "_", rig_id.strip())[:64]
    return token or "default"


@dataclass(frozen=True)
class Subjects:
    """Subject names of one rig."""

    samples: str
    state: str
    events: str
    scene: str
    snapshot: str

    @classmethod
    def of(cls, rig_id: str) -> Subjects:
        if not re.match(RIG_ID_PATTERN, rig_id):
            raise ValueError(f"rig id {rig_id!r} must match {RIG_ID_PATTERN}")
        base = f"flexlab.{rig_id}"
        return cls(*(f"{base}.{name}" for name in (*PUBLIC_STREAMS, "snapshot")))

    def streams(self) -> tuple[str, ...]:
        """The subjects published continuously (what a viewer subscribes to)."""
        return (self.samples, self.state, self.events, self.scene)

    def to_dict(self) -> dict[str, str]:
        return asdict(self)
