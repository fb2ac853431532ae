"""The class queue: waiting list, queue flags, rejoin blocks, sessions and their runs.

Revision ID: 0001
Revises:
Create Date: 2026-12-16
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "queue_entries",
        sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
        sa.Column("rig", sa.String(64), nullable=False, index=True),
        sa.Column("position", sa.Integer, nullable=False),
        sa.Column("name", sa.String(64), nullable=False),
        sa.Column("token_sha256", sa.String(64), nullable=False),
        sa.Column("joined_at", sa.Float, nullable=False),
    )
    op.create_table(
        "queue_flags",
        sa.Column("rig", sa.String(64), primary_key=True),
        sa.Column("paused", sa.Boolean, nullable=False),
        sa.Column("maintenance", sa.Boolean, nullable=False),
        sa.Column("message", sa.String(500), nullable=False),
    )
    op.create_table(
        "rejoin_blocks",
        sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
        sa.Column("rig", sa.String(64), nullable=False, index=True),
        sa.Column("key", sa.String(80), nullable=False),
        sa.Column("until", sa.Float, nullable=False),
    )
    op.create_table(
        "sessions",
        sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
        sa.Column("rig", sa.String(64), nullable=False, index=True),
        sa.Column("name", sa.String(64), nullable=False),
        sa.Column("lecturer", sa.Boolean, nullable=False),
        sa.Column("offered_at", sa.Float, nullable=False, index=True),
        sa.Column("started_at", sa.Float, nullable=True),
        sa.Column("ended_at", sa.Float, nullable=True),
        sa.Column("end_reason", sa.String(16), nullable=True),
        sa.Column("detail", sa.String(200), nullable=True),
    )
    op.create_table(
        "session_runs",
        sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
        sa.Column(
            "session_id", sa.Integer, sa.ForeignKey("sessions.id"), nullable=False, index=True
        ),
        sa.Column("run_id", sa.Integer, nullable=False),
        sa.Column("operator", sa.String(64), nullable=True),
        sa.Column("started_at", sa.Float, nullable=False),
    )


def downgrade() -> None:
    for table in ("session_runs", "sessions", "rejoin_blocks", "queue_flags", "queue_entries"):
        op.drop_table(table)
