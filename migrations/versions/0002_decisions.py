"""Decisions served to each building.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-13
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

from service.storage.base import UTCDateTime

revision: str = "0002"
down_revision: str | Sequence[str] | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "decisions",
        sa.Column("building_id", sa.String(length=36), nullable=False),
        sa.Column("ts", UTCDateTime(), nullable=False),
        sa.Column("served_at", UTCDateTime(), nullable=False),
        sa.Column("source", sa.String(length=16), nullable=False),
        sa.Column("model_version", sa.Integer(), nullable=True),
        sa.Column("supply_airflow_m3s", sa.Double(), nullable=False),
        sa.Column("setpoint_c", sa.Double(), nullable=False),
        sa.Column("hvac_power_w", sa.Double(), nullable=False),
        sa.Column("reason", sa.String(length=500), nullable=False),
        sa.ForeignKeyConstraint(
            ["building_id"], ["buildings.id"], name=op.f("fk_decisions_building_id_buildings"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("building_id", "ts", name=op.f("pk_decisions")),
    )


def downgrade() -> None:
    op.drop_table("decisions")
