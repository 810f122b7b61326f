"""Buildings, readings and forecast points.

Revision ID: 0001
Revises:
Create Date: 2026-12-13
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

from service.storage.base import UTCDateTime

revision: str = "0001"
down_revision: str | Sequence[str] | None = None
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "buildings",
        sa.Column("id", sa.String(length=36), nullable=False),
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("timezone", sa.String(length=64), nullable=False),
        sa.Column("comfort_occupied_lower_c", sa.Double(), nullable=False),
        sa.Column("comfort_occupied_upper_c", sa.Double(), nullable=False),
        sa.Column("comfort_unoccupied_lower_c", sa.Double(), nullable=False),
        sa.Column("comfort_unoccupied_upper_c", sa.Double(), nullable=False),
        sa.Column("hvac_supply_air_temp_c", sa.Double(), nullable=False),
        sa.Column("hvac_airflow_min_m3s", sa.Double(), nullable=False),
        sa.Column("hvac_airflow_max_m3s", sa.Double(), nullable=False),
        sa.Column("peak_start", sa.Time(), nullable=False),
        sa.Column("peak_end", sa.Time(), nullable=False),
        sa.Column("gateway_token_hash", sa.String(length=64), nullable=False),
        sa.Column("created_at", UTCDateTime(), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_buildings")),
        sa.UniqueConstraint("gateway_token_hash", name=op.f("uq_buildings_gateway_token_hash")),
    )
    op.create_table(
        "readings",
        sa.Column("building_id", sa.String(length=36), nullable=False),
        sa.Column("ts", UTCDateTime(), nullable=False),
        sa.Column("zone_temp_c", sa.Double(), nullable=False),
        sa.Column("outdoor_temp_c", sa.Double(), nullable=False),
        sa.Column("solar_w_m2", sa.Double(), nullable=False),
        sa.Column("occupancy", sa.Double(), nullable=False),
        sa.Column("hvac_power_w", sa.Double(), nullable=False),
        sa.Column("supply_airflow_m3s", sa.Double(), nullable=False),
        sa.Column("created_at", UTCDateTime(), nullable=False),
        sa.Column("updated_at", UTCDateTime(), nullable=False),
        sa.ForeignKeyConstraint(
            ["building_id"],
            ["buildings.id"],
            name=op.f("fk_readings_building_id_buildings"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("building_id", "ts", name=op.f("pk_readings")),
    )
    op.create_table(
        "forecast_points",
        sa.Column("building_id", sa.String(length=36), nullable=False),
        sa.Column("ts", UTCDateTime(), nullable=False),
        sa.Column("issued_at", UTCDateTime(), nullable=False),
        sa.Column("outdoor_temp_c", sa.Double(), nullable=False),
        sa.Column("solar_w_m2", sa.Double(), nullable=False),
        sa.Column("created_at", UTCDateTime(), nullable=False),
        sa.ForeignKeyConstraint(
            ["building_id"],
            ["buildings.id"],
            name=op.f("fk_forecast_points_building_id_buildings"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("building_id", "ts", "issued_at", name=op.f("pk_forecast_points")),
    )


def downgrade() -> None:
    op.drop_table("forecast_points")
    op.drop_table("readings")
    op.drop_table("buildings")
