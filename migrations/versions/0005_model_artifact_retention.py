"""model_versions.artifacts_pruned_at: when retention emptied a version's artifacts.

Retention (``service.domain.registry.prune_artifacts``, after every training run) empties the
artifacts of old versions and sets this column; the rows stay. A nullable column: no rewrite of the
table, existing versions keep their artifacts (NULL) until the next training run of their building.

Revision ID: 0005
Revises: 0004
Create Date: model-version artifact retention
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

from service.storage.base import UTCDateTime

revision: str = "0005"
down_revision: str | Sequence[str] | None = "0004"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.add_column("model_versions", sa.Column("artifacts_pruned_at", UTCDateTime(), nullable=True))


def downgrade() -> None:
    # The emptied artifacts stay empty (b""): an older release sees them as unreadable checkpoints.
    with op.batch_alter_table("model_versions") as batch:
        batch.drop_column("artifacts_pruned_at")
