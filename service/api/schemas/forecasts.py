"""Weather forecasts: a point at ``timestamp`` describes the 15-minute interval ending there."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from service.api.schemas.common import GridTimestamp, Timestamp, bounded
from service.domain.readings import READING_RANGES as R

_POINT: dict[str, Any] = {
    "timestamp": "2024-06-01T16:00:00-07:00",
    "outdoor_temp_c": 32.5,
    "solar_w_m2": 520.0,
}


class ForecastPointBase(BaseModel):
    """One forecast point."""

    timestamp: GridTimestamp
    outdoor_temp_c: bounded(*R["outdoor_temp_c"], "degC, outdoor dry bulb", 32.5)  # type: ignore[valid-type]
    solar_w_m2: bounded(*R["solar_w_m2"], "W/m2, global horizontal", 520.0)  # type: ignore[valid-type]


class ForecastPointCreate(ForecastPointBase):
    """A point as posted; unknown fields are rejected."""

    model_config = ConfigDict(extra="forbid")


class ForecastCreate(BaseModel):
    """One forecast issue; for each timestamp the latest ``issued_at`` wins."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={"examples": [{"issued_at": "2024-06-01T15:00:00-07:00", "points": [_POINT]}]},
    )

    issued_at: Timestamp
    points: list[ForecastPointCreate] = Field(
        description="At most MODNN_MAX_BATCH_ROWS points, unique timestamps"
    )


class ForecastPointPublic(ForecastPointBase):
    """The winning point for a timestamp, with the issue it came from."""

    issued_at: Timestamp


class ForecastIngestPublic(BaseModel):
    """How the issue changed the table."""

    inserted: int
    updated: int
    unchanged: int


class ForecastPublic(BaseModel):
    """The winning forecast over a time range, ordered by time."""

    points: list[ForecastPointPublic]
