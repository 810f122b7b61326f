"""Training runs: queue one, watch its progress, see what it produced."""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from service.api.schemas.common import Timestamp
from service.storage.models import ModelVersion, TrainingRun

ModelKind = Literal["modnn", "lstm"]


class TrainingRunCreate(BaseModel):
    """A run to queue; every field is optional."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={"examples": [{}, {"kinds": ["modnn"], "data_end": "2017-06-15T00:00:00-07:00"}]},
    )

    data_start: Timestamp | None = Field(
        default=None,
        description="first reading to use (inclusive); before data_end when both are given",
        examples=["2017-06-01T00:00:00-07:00"],
    )
    data_end: Timestamp | None = Field(
        default=None,
        description="last reading to use (inclusive); default: the latest reading now",
        examples=["2017-06-15T00:00:00-07:00"],
    )
    kinds: list[ModelKind] | None = Field(
        default=None,
        min_length=1,
        description="model kinds to train, each at most once; default MODNN_TRAINING_KINDS (modnn, lstm)",
        json_schema_extra={"uniqueItems": True},  # checked below, with its own message
    )

    @model_validator(mode="after")
    def _check(self) -> TrainingRunCreate:
        if self.kinds is not None and len(set(self.kinds)) != len(self.kinds):
            raise ValueError("kinds must not repeat")
        if self.data_start is not None and self.data_end is not None and self.data_start >= self.data_end:
            raise ValueError("data_start must be before data_end")
        return self


class TrainingProgressPublic(BaseModel):
    """Where the run is: stage (queued, starting, loading, training <kind>, evaluating, gating,
    training policy, promoting, done, failed), and the epoch and losses (MSE, degC^2) of the current kind."""

    model_config = ConfigDict(extra="allow")

    stage: str = Field(examples=["training modnn"])
    kind: str | None = Field(default=None, examples=["modnn"])
    epoch: int | None = Field(default=None, examples=[12])
    max_epochs: int | None = Field(default=None, examples=[80])
    train_loss: float | None = Field(default=None, examples=[0.21])
    val_loss: float | None = Field(default=None, examples=[0.34])
    updated_at: datetime | None = None


class ModelVersionRef(BaseModel):
    """A version a run produced."""

    version: int
    kind: str
    status: str


class TrainingRunPublic(BaseModel):
    """A training run: status (queued, running, succeeded, failed), timings, trigger, outcome, progress."""

    id: str
    building_id: str
    status: str = Field(examples=["running"])
    trigger: str = Field(examples=["data"], description="manual, schedule or data")
    kinds: list[str]
    requested_by: str = Field(examples=["admin"])
    data_start: datetime | None = Field(description="first reading used (null: from the first stored)")
    data_end: datetime | None = Field(description="last reading used, fixed when the run was queued")
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    duration_s: float | None = Field(description="finished_at - started_at")
    attempt: int = Field(description="claims so far (a worker that vanished re-queues the run)")
    progress: TrainingProgressPublic | None
    versions: list[ModelVersionRef]
    result: dict[str, Any] | None = Field(
        description="promoted_version, champion_version, versions, summary, data window, seconds"
    )
    error: str | None = Field(description="why the run failed", examples=[None])

    @classmethod
    def from_model(cls, run: TrainingRun, versions: list[ModelVersion]) -> TrainingRunPublic:
        """Build the public view of a run and the versions it produced."""
        duration = (run.finished_at - run.started_at).total_seconds() if run.finished_at and run.started_at else None
        return cls(
            id=run.id,
            building_id=run.building_id,
            status=run.status,
            trigger=run.trigger,
            kinds=list(run.kinds),
            requested_by=run.requested_by,
            data_start=run.data_start,
            data_end=run.data_end,
            created_at=run.created_at,
            started_at=run.started_at,
            finished_at=run.finished_at,
            duration_s=duration,
            attempt=run.attempt,
            progress=TrainingProgressPublic(**run.progress) if run.progress else None,
            versions=[ModelVersionRef(version=v.version, kind=v.kind, status=v.status) for v in versions],
            result=run.result,
            error=run.error,
        )


class TrainingRunsPublic(BaseModel):
    """A building's runs, newest first."""

    training_runs: list[TrainingRunPublic]
