"""Model versions, their gate reports, admin actions on the champion, the audit log, dashboard views."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from service.api.schemas.common import NOT_BLANK_PATTERN
from service.storage.models import ModelAuditEntry, ModelVersion


class GateCheckPublic(BaseModel):
    """One gate check: the measured value, its limit, whether it passed and why."""

    name: str = Field(examples=["trv_plus_ch"])
    value: float | None = Field(examples=[0.0])
    threshold: float | None = Field(examples=[0.0])
    passed: bool
    reason: str = Field(examples=["TRV+ (degC*h) 0 <= 0"])


class GateReportPublic(BaseModel):
    """The gate verdict and its checks (TRV+, TRV-, MMD, MAE, the dT/du search, TRV under probe
    sequences, champion MAE)."""

    model_config = ConfigDict(extra="allow")

    passed: bool
    checks: list[GateCheckPublic]
    champion_version: int | None = Field(default=None, description="the champion it was compared with")
    champion_mae_c: float | None = Field(default=None, description="that champion's MAE on this test window")


class ModelVersionSummary(BaseModel):
    """A model version as listed: kind, status, metrics and gate verdict (no artifacts)."""

    version: int
    kind: str = Field(examples=["modnn"])
    status: str = Field(examples=["champion"], description="candidate, rejected, champion or retired")
    status_reason: str | None
    created_at: datetime
    promoted_at: datetime | None
    training_run_id: str | None
    data_start: datetime
    data_end: datetime
    metrics: dict[str, float | None] = Field(
        description="mae_c, rmse_c, mape_pct (test split), trv_plus_ch, trv_minus_ch (degC*h), mmd, "
        "jacobian_min (degC/kW), trv_probe_ch (degC*h), probe_seconds, ..."
    )
    gate: GateReportPublic
    has_policy: bool = Field(description="a control law was trained on this model")
    artifacts_pruned_at: datetime | None = Field(
        default=None,
        description="when retention (MODNN_MODEL_KEEP_ARTIFACTS) emptied the weights and control law; "
        "a pruned version cannot be promoted, rolled back to or inspected",
    )

    @classmethod
    def from_model(cls, mv: ModelVersion, *, has_policy: bool) -> ModelVersionSummary:
        """Build the summary of a stored version."""
        return cls(**_summary_fields(mv), has_policy=has_policy)


class ModelVersionDetail(ModelVersionSummary):
    """A model version with its training curves, config, data digest and control-law evaluation."""

    data_digest: str = Field(description="sha256 of the readings used (UTC ISO time and values, one line each)")
    config: dict[str, Any]
    history: list[dict[str, Any]] = Field(description="per epoch: epoch, train_loss, val_loss (degC^2), seconds")
    policy_metrics: dict[str, Any] | None = Field(description="the control law's offline closed-loop evaluation")

    @classmethod
    def from_detail(cls, mv: ModelVersion, *, has_policy: bool) -> ModelVersionDetail:
        """Build the detail view of a stored version."""
        return cls(
            **_summary_fields(mv),
            has_policy=has_policy,
            data_digest=mv.data_digest,
            config=mv.config,
            history=mv.history,
            policy_metrics=mv.policy_metrics,
        )


def _summary_fields(mv: ModelVersion) -> dict[str, Any]:
    return {
        "version": mv.version,
        "kind": mv.kind,
        "status": mv.status,
        "status_reason": mv.status_reason,
        "created_at": mv.created_at,
        "promoted_at": mv.promoted_at,
        "training_run_id": mv.training_run_id,
        "data_start": mv.data_start,
        "data_end": mv.data_end,
        "metrics": mv.metrics,
        "gate": mv.gate,
        "artifacts_pruned_at": mv.artifacts_pruned_at,
    }


class ModelVersionsPublic(BaseModel):
    """A building's versions, newest first, and which one is the champion."""

    champion_version: int | None
    models: list[ModelVersionSummary]


def _promote_schema(schema: dict[str, Any]) -> None:
    """The example, and the rule the registry checks: ``force: true`` needs a reason that is not blank."""
    schema["examples"] = [{"reason": "better on the heat wave", "force": False}]
    schema["if"] = {"properties": {"force": {"const": True}}, "required": ["force"]}
    schema["then"] = {"properties": {"reason": {"pattern": NOT_BLANK_PATTERN}}, "required": ["reason"]}


class PromoteRequest(BaseModel):
    """Make a version the champion. ``force`` overrides a failed gate or a missing control law, with a
    reason that is not blank (422 otherwise)."""

    model_config = ConfigDict(extra="forbid", json_schema_extra=_promote_schema)

    reason: str = Field(default="", max_length=2000)
    force: bool = False


class RollbackRequest(BaseModel):
    """Go back to the previous champion (per the audit log)."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"reason": "v7 oscillates"}]})

    reason: str = Field(default="", max_length=2000)


class AuditEntryPublic(BaseModel):
    """One audit entry: who did what to the champion (or to the control settings), when, from what to what, and why."""

    id: int
    at: datetime
    actor: str = Field(examples=["admin"])
    action: str = Field(
        examples=["promote"],
        description="promote, force_promote, auto_promote, rollback, reject, prune, control_settings",
    )
    from_version: int | None
    to_version: int | None
    reason: str
    details: dict[str, Any] | None = Field(
        default=None,
        description='what changed, for control_settings: {field: {"from": old, "to": new}}; null otherwise',
        examples=[{"comfort_weight": {"from": 50.0, "to": 80.0}}],
    )

    @classmethod
    def from_model(cls, entry: ModelAuditEntry) -> AuditEntryPublic:
        """Build the public view of an audit entry."""
        return cls(
            id=entry.id,
            at=entry.at,
            actor=entry.actor,
            action=entry.action,
            from_version=entry.from_version,
            to_version=entry.to_version,
            reason=entry.reason,
            details=entry.details,
        )


class AuditLogPublic(BaseModel):
    """A building's audit log, oldest first."""

    entries: list[AuditEntryPublic]


# --- dashboard views -------------------------------------------------------------------------------


class WindowInfo(BaseModel):
    """Which test window a view shows: its index among the model's test windows and its decision time."""

    version: int
    window: int = Field(description="0-based index among the test windows (default: the last)")
    n_windows: int
    decision_timestamp: str
    data_digest_matches: bool = Field(
        description="the stored readings of the data window still hash to the version's digest"
    )


class JacobianPublic(WindowInfo):
    """dT_{t+k}/du_{t+j} over the horizon, degC per kW: row k = output step, column j = input step."""

    units: str
    matrix: list[list[float]]
    min_causal: float = Field(description="smallest entry on or below the diagonal (ModNN: > 0)")
    max_abs_noncausal: float = Field(description="largest |entry| above the diagonal (must be 0)")


class ConsistencyPublic(WindowInfo):
    """TRV what-ifs of one window (recorded u, maximum cooling, no cooling) and the MMD scatter."""

    trajectories: dict[str, Any] = Field(
        description="timestamps, measured_c, predicted_c, max_cooling_c, no_cooling_c and the power sequences"
    )
    mmd: dict[str, Any] = Field(description="model_pairs and data_pairs of (delta u W, delta T degC), and the MMD")


class PredictionWindow(BaseModel):
    """96-step prediction vs measured from one decision point."""

    window: int
    decision_timestamp: str
    timestamps: list[str]
    measured_c: list[float | None]
    predicted_c: list[float | None]


class PredictionsPublic(BaseModel):
    """Predictions vs measured for sample test windows (or the one asked for)."""

    version: int
    n_windows: int
    data_digest_matches: bool
    windows: list[PredictionWindow]
