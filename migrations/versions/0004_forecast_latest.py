"""forecast_latest: the winning forecast point per (building, ts), backfilled from forecast_points.

The winner of a timestamp is its point of the latest ``issued_at``. From this revision on the service
keeps the table exact in the same transaction as every write to ``forecast_points``
(``service.domain.forecasts``); the upgrade fills it with the winners of the points already stored, in
the migration's transaction, so no issue stored before it is lost to the decision path. Run it
before starting the new code (``modnn migrate``, then ``modnn serve --no-migrate``, as deploy/ does):
an issue an old process stores after the upgrade reaches ``forecast_points`` only, until a later issue
covering the same timestamps replaces its points here.

Revision ID: 0004
Revises: 0003
Create Date: forecast winners table (decision path reads 96 rows)
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

from service.storage.base import UTCDateTime

revision: str = "0004"
down_revision: str | Sequence[str] | None = "0003"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

# The latest issue per (building_id, ts); issued_at is part of forecast_points' key, so the join finds
# exactly one row per winner. Portable SQL (SQLite stores the times as fixed-width text, which orders
# like the times; Postgres as timestamptz).
BACKFILL = sa.text(
    """
    INSERT INTO forecast_latest (building_id, ts, issued_at, outdoor_temp_c, solar_w_m2)
    SELECT p.building_id, p.ts, p.issued_at, p.outdoor_temp_c, p.solar_w_m2
    FROM forecast_points AS p
    JOIN (
        SELECT building_id, ts, MAX(issued_at) AS issued_at
        FROM forecast_points
        GROUP BY building_id, ts
    ) AS w ON p.building_id = w.building_id AND p.ts = w.ts AND p.issued_at = w.issued_at
    """
)


def upgrade() -> None:
    op.create_table(
        "forecast_latest",
        sa.Column("building_id", sa.String(length=36), nullable=False),
        sa.Column("ts", UTCDateTime(), nullable=False),
        sa.Column("issued_at", UTCDateTime(), nullable=False),
        sa.Column("outdoor_temp_c", sa.Double(), nullable=False),
        sa.Column("solar_w_m2", sa.Double(), nullable=False),
        sa.ForeignKeyConstraint(
            ["building_id"],
            ["buildings.id"],
            name=op.f("fk_forecast_latest_building_id_buildings"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("building_id", "ts", name=op.f("pk_forecast_latest")),
        sqlite_with_rowid=False,  # SQLite: rows clustered on the key (the decision read is one range search)
    )
    op.execute(BACKFILL)


def downgrade() -> None:
    op.drop_table("forecast_latest")
