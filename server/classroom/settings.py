"""The class settings, read like the server's (environment prefix ``FLEXLAB_``).

Kept beside the queue until the server's ``Settings`` carries these fields; every name here is
the one ``server.config.Settings`` should take over (``FLEXLAB_SLOT_S`` and so on).
"""

from __future__ import annotations

from pathlib import Path

from pydantic import Field, SecretStr
from pydantic_settings import BaseSettings, SettingsConfigDict

from ..db import default_url
from .queue import QueueConfig

__all__ = ["ClassSettings"]


class ClassSettings(BaseSettings):
    """Slot rules and the database of the class queue."""

    model_config = SettingsConfigDict(env_prefix="FLEXLAB_", extra="ignore", frozen=True)

    slot_s: float = Field(600.0, gt=0.0, le=86_400.0, description="[s] one student's slot.")
    confirm_s: float = Field(
        60.0, gt=0.0, le=3600.0, description="[s] to confirm an offered slot, or be skipped."
    )
    handover_s: float = Field(
        10.0, ge=0.0, le=600.0, description="[s] idle gap after a slot (the rig is homed)."
    )
    rejoin_block_s: float = Field(
        120.0, ge=0.0, le=86_400.0, description="[s] a removed student may not rejoin for this."
    )
    class_code: SecretStr | None = Field(
        None, description="Code students type to join (unset: anyone may join)."
    )
    queue_max: int = Field(
        200, ge=1, le=100_000, description="People waiting at most; beyond: 429 queue_full."
    )
    join_rate_per_s: float = Field(
        2.0, gt=0.0, le=1000.0, description="[1/s] joins per client address, after the burst."
    )
    join_burst: int = Field(
        60, ge=1, le=100_000, description="Joins at once per client address (a class's NAT)."
    )
    database_url: str | None = Field(
        None, description="SQLAlchemy URL of the lab database (default: SQLite in data_dir)."
    )
    data_dir: Path = Field(Path("data/runs"), description="Where runs (and lab.db) are kept.")
    rig_id: str = Field(
        "default", min_length=1, max_length=64, description="This rig's name in a shared database."
    )

    def url(self) -> str:
        return self.database_url or default_url(self.data_dir)

    def queue_config(self, lease_ttl_s: float) -> QueueConfig:
        code = self.class_code.get_secret_value() if self.class_code else None
        return QueueConfig(
            slot_s=self.slot_s,
            confirm_s=self.confirm_s,
            handover_s=self.handover_s,
            lease_ttl_s=lease_ttl_s,
            rejoin_block_s=self.rejoin_block_s,
            class_code=code or None,
            queue_max=self.queue_max,
        )
