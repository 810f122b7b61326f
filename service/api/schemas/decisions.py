"""Decisions: what the building applies for the 15-minute interval STARTING at ``timestamp``."""

from __future__ import annotations

from datetime import datetime
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from service.api.schemas.common import GRID_RULE, GridTimestamp
from service.api.schemas.readings import ReadingCountsPublic, ReadingCreate, TrainingRunRef


class PlanStepPublic(BaseModel):
    """One planned interval, ending at ``timestamp``."""

    timestamp: datetime = Field(description="end of the planned interval (UTC)")
    supply_airflow_m3s: float = Field(description="m3/s, within the building's limits")
    hvac_power_w: float = Field(description="W delivered to the zone air, + heating / - cooling")
    predicted_zone_temp_c: float | None = Field(description="degC at the interval's end; null for the fallback")


class DecisionPublic(BaseModel):
    """The decision for one interval; ``source`` says who decided and ``reason`` why."""

    building_id: str
    timestamp: datetime = Field(description="start of the interval this decision controls (UTC)")
    valid_until: datetime = Field(description="end of that interval; ask again for the next one")
    supply_airflow_m3s: float = Field(description="m3/s to apply, within the building's HVAC limits")
    setpoint_c: float = Field(description="active upper comfort bound, degC (the fallback's on-off setpoint)")
    hvac_power_w: float = Field(description="thermal power this airflow delivers at the measured zone temp, W")
    source: Literal["policy", "fallback"]
    model_version: int | None = Field(description="champion version whose control law decided; null for fallback")
    reason: str
    plan: list[PlanStepPublic] = Field(description="96 steps for the policy; the one fallback step otherwise")

    model_config = {
        "json_schema_extra": {
            "examples": [
                {
                    "building_id": "7f0c1d2e-0000-4000-8000-000000000000",
                    "timestamp": "2017-07-01T21:00:00Z",
                    "valid_until": "2017-07-01T21:15:00Z",
                    "supply_airflow_m3s": 0.16,
                    "setpoint_c": 24.0,
                    "hvac_power_w": -2170.0,
                    "source": "fallback",
                    "model_version": None,
                    "reason": "no_champion: no model has passed the gate for this building yet",
                    "plan": [],
                }
            ]
        }
    }


class DecisionRequest(BaseModel):
    """The readings that just ended and the interval to decide: ``POST .../readings`` and then ``GET
    .../decision?at=`` in one request."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{
        "at": "2024-06-01T15:15:00-07:00",
        "readings": [{"timestamp": "2024-06-01T15:15:00-07:00", "zone_temp_c": 24.3, "outdoor_temp_c": 31.0,
                      "solar_w_m2": 640.0, "occupancy": 0.0, "hvac_power_w": -2150.0, "supply_airflow_m3s": 0.16}],
    }]})

    at: GridTimestamp = Field(description=f"start of the interval to control: ISO 8601 with a UTC offset, {GRID_RULE}")
    readings: list[ReadingCreate] = Field(
        default_factory=list,
        description="Ingested first, exactly as by POST .../readings (at most MODNN_MAX_BATCH_ROWS, 413 past it; "
        "one bad row refuses the request, and then nothing is written and no decision is made); may be empty.",
    )


class DecisionIngestPublic(DecisionPublic):
    """The decision, made after the request's readings were stored, and what the readings did."""

    model_config = {"json_schema_extra": {"examples": [{
        **DecisionPublic.model_config["json_schema_extra"]["examples"][0],  # type: ignore[index]
        "readings": {"inserted": 1, "updated": 0, "unchanged": 0}, "training_run": None,
    }]}}

    readings: ReadingCountsPublic
    training_run: TrainingRunRef | None = Field(
        default=None, description="the building's queued or running training run, as POST .../readings reports it")


class StoredDecisionPublic(BaseModel):
    """A decision as stored: which source (and model version) controlled the interval starting at ``timestamp``."""

    timestamp: datetime
    served_at: datetime
    source: Literal["policy", "fallback"]
    model_version: int | None
    supply_airflow_m3s: float
    setpoint_c: float
    hvac_power_w: float
    reason: str


class DecisionsPublic(BaseModel):
    """A page of stored decisions, ordered by time; ``next_start`` continues it."""

    decisions: list[StoredDecisionPublic]
    next_start: datetime | None = None
