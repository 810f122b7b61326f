"""SQLAlchemy 2 models of the service (typed ``Mapped[]`` columns).

Units are in the column names (``_c`` degC, ``_w`` W, ``_w_m2`` W/m2, ``_m3s`` m3/s);
every time is an aware UTC datetime (:class:`~service.storage.base.UTCDateTime`).
"""

from __future__ import annotations

from datetime import datetime, time
from typing import Any

from sqlalchemy import (
    JSON,
    Double,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    String,
    Text,
    Time,
    UniqueConstraint,
    text,
)
from sqlalchemy.orm import Mapped, mapped_column

from service.storage.base import Base, UTCDateTime, utcnow


class Building(Base):
    """A building the service learns and controls, with its comfort band, HVAC limits and peak window."""

    __tablename__ = "buildings"

    id: Mapped[str] = mapped_column(String(36), primary_key=True)  # uuid4, canonical text form
    name: Mapped[str] = mapped_column(String(200))
    timezone: Mapped[str] = mapped_column(String(64))  # IANA name, e.g. "America/Denver", "Etc/GMT+7"
    comfort_occupied_lower_c: Mapped[float] = mapped_column(Double)
    comfort_occupied_upper_c: Mapped[float] = mapped_column(Double)
    comfort_unoccupied_lower_c: Mapped[float] = mapped_column(Double)
    comfort_unoccupied_upper_c: Mapped[float] = mapped_column(Double)
    hvac_supply_air_temp_c: Mapped[float] = mapped_column(Double)
    hvac_airflow_min_m3s: Mapped[float] = mapped_column(Double)
    hvac_airflow_max_m3s: Mapped[float] = mapped_column(Double)
    peak_start: Mapped[time] = mapped_column(Time)  # local wall-clock time in the building's zone
    peak_end: Mapped[time] = mapped_column(Time)
    # Control settings (service.domain.buildings.ControlSettings: meaning, ranges and defaults; the
    # domain writes every column, the server defaults only filled the rows that predate migration 0006).
    control_mode: Mapped[str] = mapped_column(String(16))  # "policy" | "mpc"
    control_comfort_weight: Mapped[float] = mapped_column(Double)  # cost per degC*h above the band
    control_peak_price: Mapped[float] = mapped_column(Double)  # relative energy price in the peak window
    control_demand_weight: Mapped[float] = mapped_column(Double)  # cost per kW of peak-window cooling
    control_comfort_margin_c: Mapped[float] = mapped_column(Double)  # degC below the upper bound aimed for
    # sha256 hex of the gateway token; the token itself is shown once at creation and never stored.
    gateway_token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class Reading(Base):
    """One 15-minute sensor reading, describing the interval that ENDS at ``ts``.

    ``zone_temp_c`` is the zone air temperature at ``ts``; the other values are the
    interval's means. ``hvac_power_w`` is the thermal power delivered to the zone air
    (+ heating, - cooling). The primary key (building_id, ts) is the uniqueness the
    idempotent upsert relies on.
    """

    __tablename__ = "readings"

    building_id: Mapped[str] = mapped_column(
        String(36), ForeignKey("buildings.id", ondelete="CASCADE"), primary_key=True
    )
    ts: Mapped[datetime] = mapped_column(UTCDateTime, primary_key=True)
    zone_temp_c: Mapped[float] = mapped_column(Double)
    outdoor_temp_c: Mapped[float] = mapped_column(Double)
    solar_w_m2: Mapped[float] = mapped_column(Double)
    occupancy: Mapped[float] = mapped_column(Double)  # 0..1 of the design occupancy
    hvac_power_w: Mapped[float] = mapped_column(Double)
    supply_airflow_m3s: Mapped[float] = mapped_column(Double)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class ForecastPoint(Base):
    """One point of a weather forecast issue; for a given ``ts`` the latest ``issued_at`` wins."""

    __tablename__ = "forecast_points"

    building_id: Mapped[str] = mapped_column(
        String(36), ForeignKey("buildings.id", ondelete="CASCADE"), primary_key=True
    )
    ts: Mapped[datetime] = mapped_column(UTCDateTime, primary_key=True)
    issued_at: Mapped[datetime] = mapped_column(UTCDateTime, primary_key=True)
    outdoor_temp_c: Mapped[float] = mapped_column(Double)
    solar_w_m2: Mapped[float] = mapped_column(Double)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class ForecastLatest(Base):
    """The winning forecast point per (building, ``ts``): the point of the latest ``issued_at`` in
    ``forecast_points``, maintained in the same transaction as every write there
    (``service.domain.forecasts``), so the decision path reads its horizon as one primary-key range
    (96 rows) instead of every issue's. On SQLite the table is WITHOUT ROWID: the rows live in the
    primary key's b-tree, so that range is one search, no second lookup per row."""

    __tablename__ = "forecast_latest"
    __table_args__ = {"sqlite_with_rowid": False}

    building_id: Mapped[str] = mapped_column(
        String(36), ForeignKey("buildings.id", ondelete="CASCADE"), primary_key=True
    )
    ts: Mapped[datetime] = mapped_column(UTCDateTime, primary_key=True)
    issued_at: Mapped[datetime] = mapped_column(UTCDateTime)  # of the winning issue
    outdoor_temp_c: Mapped[float] = mapped_column(Double)
    solar_w_m2: Mapped[float] = mapped_column(Double)


class Decision(Base):
    """A decision served for the 15-minute interval that STARTS at ``ts`` (one row per interval).

    ``source`` is "policy" (the champion's control law, ``model_version`` set) or
    "fallback" (the on-off rule, ``reason`` says why). A repeated request for the
    same interval replaces the row: the stored decision is the last one served.
    """

    __tablename__ = "decisions"

    building_id: Mapped[str] = mapped_column(
        String(36), ForeignKey("buildings.id", ondelete="CASCADE"), primary_key=True
    )
    ts: Mapped[datetime] = mapped_column(UTCDateTime, primary_key=True)
    served_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    source: Mapped[str] = mapped_column(String(16))
    model_version: Mapped[int | None] = mapped_column(Integer, nullable=True)
    supply_airflow_m3s: Mapped[float] = mapped_column(Double)
    setpoint_c: Mapped[float] = mapped_column(Double)
    hvac_power_w: Mapped[float] = mapped_column(Double)
    reason: Mapped[str] = mapped_column(String(500))


# --- model registry and training runs ---------------------------------------------------------

# Statuses of a training run; a building has at most one run in ACTIVE_RUN_STATUSES at a time
# (partial unique index below), which is what makes "one run per building" hold across processes.
RUN_STATUSES = ("queued", "running", "succeeded", "failed")
ACTIVE_RUN_STATUSES = ("queued", "running")
RUN_TRIGGERS = ("manual", "schedule", "data")
VERSION_STATUSES = ("candidate", "rejected", "champion", "retired")
AUDIT_ACTIONS = ("promote", "force_promote", "auto_promote", "rollback", "reject", "prune", "control_settings")

_ACTIVE_RUN_WHERE = text("status IN ('queued', 'running')")
_CHAMPION_WHERE = text("status = 'champion'")


class TrainingRun(Base):
    """One training run of a building: queued, claimed by a worker under a lease, then finished.

    ``data_start``/``data_end`` bound the readings it trains on (``data_start <= ts <= data_end``,
    both inclusive; ``data_end`` is fixed when the run is queued: the latest reading then, unless
    the caller asked for another end), so a run always trains on the same data and the data
    trigger knows where the last run stopped. ``progress`` is written by the training process
    (stage, kind, epoch, losses), throttled.
    """

    __tablename__ = "training_runs"
    __table_args__ = (
        Index(
            "uq_training_runs_active_building",
            "building_id",
            unique=True,
            sqlite_where=_ACTIVE_RUN_WHERE,
            postgresql_where=_ACTIVE_RUN_WHERE,
        ),
        Index("ix_training_runs_building_created", "building_id", "created_at"),
        Index("ix_training_runs_status_created", "status", "created_at"),
    )

    id: Mapped[str] = mapped_column(String(36), primary_key=True)  # uuid4
    building_id: Mapped[str] = mapped_column(String(36), ForeignKey("buildings.id", ondelete="CASCADE"))
    status: Mapped[str] = mapped_column(String(16))  # RUN_STATUSES
    trigger: Mapped[str] = mapped_column(String(16))  # RUN_TRIGGERS
    kinds: Mapped[list[str]] = mapped_column(JSON)  # model kinds to train, e.g. ["modnn", "lstm"]
    requested_by: Mapped[str] = mapped_column(String(100))  # Principal.actor, or "scheduler"
    data_start: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    data_end: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    started_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)  # first claim
    finished_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    attempt: Mapped[int] = mapped_column(Integer, default=0)  # claims so far (a lost lease re-queues)
    lease_owner: Mapped[str | None] = mapped_column(String(100), nullable=True)  # worker id holding it
    lease_expires_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    heartbeat_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    progress: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    result: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)  # outcome summary
    error: Mapped[str | None] = mapped_column(Text, nullable=True)  # readable reason of a failure


class ModelVersion(Base):
    """A trained model of a building, its evaluation, gate report and status; artifacts in the row.

    ``artifact`` is ``TrainedModel.to_bytes()`` (config, weights, scalers, metrics, data window),
    ``policy_artifact`` the control law trained on this model. Both are deferred: list queries
    never load them. Exactly one champion per building (partial unique index). Retention
    (``registry.prune_artifacts``) empties both artifacts of old versions and sets
    ``artifacts_pruned_at``; the row, its metrics, gate report and history stay.
    """

    __tablename__ = "model_versions"
    __table_args__ = (
        UniqueConstraint("building_id", "version"),
        Index(
            "uq_model_versions_champion_building",
            "building_id",
            unique=True,
            sqlite_where=_CHAMPION_WHERE,
            postgresql_where=_CHAMPION_WHERE,
        ),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    building_id: Mapped[str] = mapped_column(String(36), ForeignKey("buildings.id", ondelete="CASCADE"))
    version: Mapped[int] = mapped_column(Integer)  # 1, 2, ... per building
    kind: Mapped[str] = mapped_column(String(16))  # "modnn" | "lstm"
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    training_run_id: Mapped[str | None] = mapped_column(
        String(36), ForeignKey("training_runs.id", ondelete="SET NULL"), nullable=True, index=True
    )
    data_start: Mapped[datetime] = mapped_column(UTCDateTime)  # first reading used
    data_end: Mapped[datetime] = mapped_column(UTCDateTime)  # last reading used
    data_digest: Mapped[str] = mapped_column(String(64))  # sha256 hex of the readings used
    config: Mapped[dict[str, Any]] = mapped_column(JSON)  # TrainConfig as a dict
    metrics: Mapped[dict[str, Any]] = mapped_column(JSON)  # mae_c, rmse_c, mape_pct, trv_*_ch, mmd, ...
    history: Mapped[list[dict[str, Any]]] = mapped_column(JSON)  # per epoch: train/val loss degC^2
    gate: Mapped[dict[str, Any]] = mapped_column(JSON)  # {"passed", "checks": [{name, value, ...}]}
    status: Mapped[str] = mapped_column(String(16))  # VERSION_STATUSES
    status_reason: Mapped[str | None] = mapped_column(Text, nullable=True)  # why this status
    artifact: Mapped[bytes] = mapped_column(LargeBinary, deferred=True)
    policy_artifact: Mapped[bytes | None] = mapped_column(LargeBinary, nullable=True, deferred=True)
    policy_metrics: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    promoted_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)  # last promotion
    # When retention emptied ``artifact`` (b"") and ``policy_artifact`` (b"" if there was one), or None.
    artifacts_pruned_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)


class ModelAuditEntry(Base):
    """One entry of a building's audit log: who changed the champion (or rejected a version), or the
    building's control settings (action ``control_settings``, the changes in ``details``), when, why."""

    __tablename__ = "model_audit_log"
    __table_args__ = (Index("ix_model_audit_log_building_id_id", "building_id", "id"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)  # append order
    building_id: Mapped[str] = mapped_column(String(36), ForeignKey("buildings.id", ondelete="CASCADE"))
    at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    actor: Mapped[str] = mapped_column(String(100))  # Principal.actor, or "scheduler"
    action: Mapped[str] = mapped_column(String(16))  # AUDIT_ACTIONS
    from_version: Mapped[int | None] = mapped_column(Integer, nullable=True)  # champion before
    to_version: Mapped[int | None] = mapped_column(Integer, nullable=True)  # champion after (or rejected); None for prune
    reason: Mapped[str] = mapped_column(Text, default="")
    # What changed, for actions that are not version moves: control_settings {field: {"from", "to"}}.
    details: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
