"""buildings.control_*: a building's control settings; model_audit_log.details: what an entry changed.

The control settings (``service.domain.buildings.ControlSettings``) are five NOT NULL columns with
server defaults, so the buildings that exist get the defaults of this release without a rewrite by
hand: mode "policy", comfort weight 50 per degC*h, peak price 3 (the price the decision used before
it was a setting), demand weight 0, comfort margin 0.3 degC. The values are written out here, not
imported: a migration is history, and the domain's defaults may change later. A change of the
settings is audited in ``model_audit_log`` (action ``control_settings``) with the changed fields,
from and to, in the new nullable ``details`` column (NULL for the existing entries).

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-16 (the operator's trade-off)
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import sqlalchemy as sa
from alembic import op

revision: str = "0006"
down_revision: str | Sequence[str] | None = "0005"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def _control_columns() -> list[sa.Column[Any]]:
    return [
        sa.Column("control_mode", sa.String(length=16), nullable=False, server_default="policy"),
        sa.Column("control_comfort_weight", sa.Double(), nullable=False, server_default=sa.text("50.0")),
        sa.Column("control_peak_price", sa.Double(), nullable=False, server_default=sa.text("3.0")),
        sa.Column("control_demand_weight", sa.Double(), nullable=False, server_default=sa.text("0.0")),
        sa.Column("control_comfort_margin_c", sa.Double(), nullable=False, server_default=sa.text("0.3")),
    ]


def upgrade() -> None:
    for column in _control_columns():
        op.add_column("buildings", column)
    op.add_column("model_audit_log", sa.Column("details", sa.JSON(), nullable=True))


def downgrade() -> None:
    # The settings go with their columns. The control_settings audit entries stay (their reason
    # remains; an older release lists them with no versions and skips them when rolling back).
    # A plain DROP COLUMN (SQLite >= 3.35), never batch mode's copy of the table: on SQLite that
    # drops ``buildings`` with foreign keys on, which cascades to every reading and decision.
    op.drop_column("model_audit_log", "details")
    for column in reversed(_control_columns()):
        op.drop_column("buildings", column.name)
