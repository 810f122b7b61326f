"""Model registry: training runs, model versions (artifacts in the row), the model audit log.

Two partial unique indexes carry the registry's invariants in the database itself, on
SQLite and Postgres alike: at most one queued/running training run per building, and
exactly one champion per building.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-13
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

from service.storage.base import UTCDateTime

revision: str = "0003"
down_revision: str | Sequence[str] | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

ACTIVE_RUN_WHERE = sa.text("status IN ('queued', 'running')")
CHAMPION_WHERE = sa.text("status = 'champion'")


def upgrade() -> None:
    op.create_table(
        "training_runs",
        sa.Column("id", sa.String(length=36), nullable=False),
        sa.Column("building_id", sa.String(length=36), nullable=False),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("trigger", sa.String(length=16), nullable=False),
        sa.Column("kinds", sa.JSON(), nullable=False),
        sa.Column("requested_by", sa.String(length=100), nullable=False),
        sa.Column("data_start", UTCDateTime(), nullable=True),
        sa.Column("data_end", UTCDateTime(), nullable=True),
        sa.Column("created_at", UTCDateTime(), nullable=False),
        sa.Column("started_at", UTCDateTime(), nullable=True),
        sa.Column("finished_at", UTCDateTime(), nullable=True),
        sa.Column("attempt", sa.Integer(), nullable=False),
        sa.Column("lease_owner", sa.String(length=100), nullable=True),
        sa.Column("lease_expires_at", UTCDateTime(), nullable=True),
        sa.Column("heartbeat_at", UTCDateTime(), nullable=True),
        sa.Column("progress", sa.JSON(), nullable=True),
        sa.Column("result", sa.JSON(), nullable=True),
        sa.Column("error", sa.Text(), nullable=True),
        sa.ForeignKeyConstraint(
            ["building_id"],
            ["buildings.id"],
            name=op.f("fk_training_runs_building_id_buildings"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_training_runs")),
    )
    op.create_index(
        "uq_training_runs_active_building",
        "training_runs",
        ["building_id"],
        unique=True,
        sqlite_where=ACTIVE_RUN_WHERE,
        postgresql_where=ACTIVE_RUN_WHERE,
    )
    op.create_index("ix_training_runs_building_created", "training_runs", ["building_id", "created_at"])
    op.create_index("ix_training_runs_status_created", "training_runs", ["status", "created_at"])

    op.create_table(
        "model_versions",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("building_id", sa.String(length=36), nullable=False),
        sa.Column("version", sa.Integer(), nullable=False),
        sa.Column("kind", sa.String(length=16), nullable=False),
        sa.Column("created_at", UTCDateTime(), nullable=False),
        sa.Column("training_run_id", sa.String(length=36), nullable=True),
        sa.Column("data_start", UTCDateTime(), nullable=False),
        sa.Column("data_end", UTCDateTime(), nullable=False),
        sa.Column("data_digest", sa.String(length=64), nullable=False),
        sa.Column("config", sa.JSON(), nullable=False),
        sa.Column("metrics", sa.JSON(), nullable=False),
        sa.Column("history", sa.JSON(), nullable=False),
        sa.Column("gate", sa.JSON(), nullable=False),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("status_reason", sa.Text(), nullable=True),
        sa.Column("artifact", sa.LargeBinary(), nullable=False),
        sa.Column("policy_artifact", sa.LargeBinary(), nullable=True),
        sa.Column("policy_metrics", sa.JSON(), nullable=True),
        sa.Column("promoted_at", UTCDateTime(), nullable=True),
        sa.ForeignKeyConstraint(
            ["building_id"],
            ["buildings.id"],
            name=op.f("fk_model_versions_building_id_buildings"),
            ondelete="CASCADE",
        ),
        sa.ForeignKeyConstraint(
            ["training_run_id"],
            ["training_runs.id"],
            name=op.f("fk_model_versions_training_run_id_training_runs"),
            ondelete="SET NULL",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_model_versions")),
        sa.UniqueConstraint("building_id", "version", name=op.f("uq_model_versions_building_id_version")),
    )
    op.create_index(
        "uq_model_versions_champion_building",
        "model_versions",
        ["building_id"],
        unique=True,
        sqlite_where=CHAMPION_WHERE,
        postgresql_where=CHAMPION_WHERE,
    )
    op.create_index(
        op.f("ix_model_versions_training_run_id"), "model_versions", ["training_run_id"], unique=False
    )

    op.create_table(
        "model_audit_log",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("building_id", sa.String(length=36), nullable=False),
        sa.Column("at", UTCDateTime(), nullable=False),
        sa.Column("actor", sa.String(length=100), nullable=False),
        sa.Column("action", sa.String(length=16), nullable=False),
        sa.Column("from_version", sa.Integer(), nullable=True),
        sa.Column("to_version", sa.Integer(), nullable=True),
        sa.Column("reason", sa.Text(), nullable=False),
        sa.ForeignKeyConstraint(
            ["building_id"],
            ["buildings.id"],
            name=op.f("fk_model_audit_log_building_id_buildings"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_model_audit_log")),
    )
    op.create_index("ix_model_audit_log_building_id_id", "model_audit_log", ["building_id", "id"])


def downgrade() -> None:
    op.drop_index("ix_model_audit_log_building_id_id", table_name="model_audit_log")
    op.drop_table("model_audit_log")
    op.drop_index(op.f("ix_model_versions_training_run_id"), table_name="model_versions")
    op.drop_index("uq_model_versions_champion_building", table_name="model_versions")
    op.drop_table("model_versions")
    op.drop_index("ix_training_runs_status_created", table_name="training_runs")
    op.drop_index("ix_training_runs_building_created", table_name="training_runs")
    op.drop_index("uq_training_runs_active_building", table_name="training_runs")
    op.drop_table("training_runs")
