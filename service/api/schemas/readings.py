"""Readings: one 15-minute interval ENDING at ``timestamp`` (see DESIGN.md)."""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import AwareDatetime, BaseModel, ConfigDict, Field

from service.api.schemas.common import EARLIEST, LATEST, GridTimestamp, Timestamp, bounded
from service.domain.readings import READING_RANGES as R

_EXAMPLE: dict[str, Any] = {
    "timestamp": "2024-06-01T15:15:00-07:00",
    "zone_temp_c": 24.3,
    "outdoor_temp_c": 31.0,
    "solar_w_m2": 640.0,
    "occupancy": 0.0,
    "hvac_power_w": -2150.0,
    "supply_airflow_m3s": 0.16,
}


class ReadingBase(BaseModel):
    """A reading; ``zone_temp_c`` at the instant, the other values the interval's means."""

    timestamp: GridTimestamp
    zone_temp_c: bounded(*R["zone_temp_c"], "degC, zone air at the timestamp", 24.3)  # type: ignore[valid-type]
    outdoor_temp_c: bounded(*R["outdoor_temp_c"], "degC, outdoor dry bulb", 31.0)  # type: ignore[valid-type]
    solar_w_m2: bounded(*R["solar_w_m2"], "W/m2, global horizontal", 640.0)  # type: ignore[valid-type]
    occupancy: bounded(*R["occupancy"], "fraction of design occupancy", 0.0)  # type: ignore[valid-type]
    hvac_power_w: bounded(*R["hvac_power_w"], "W delivered to the zone air, + heating / - cooling", -2150.0)  # type: ignore[valid-type]
    supply_airflow_m3s: bounded(*R["supply_airflow_m3s"], "m3/s supply air", 0.16)  # type: ignore[valid-type]


class ReadingCreate(ReadingBase):
    """A reading as posted; unknown fields are rejected (422), so a typo cannot drop a value silently."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [_EXAMPLE]})


class ReadingBatchCreate(BaseModel):
    """A batch, validated whole: one bad row rejects all of it."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"readings": [_EXAMPLE]}]})

    readings: list[ReadingCreate] = Field(
        description="At most MODNN_MAX_BATCH_ROWS rows (413 past it); timestamps unique within the batch, "
        "on the 15-minute grid, at most MODNN_MAX_FUTURE_HOURS ahead and, when set, MODNN_MAX_PAST_DAYS "
        "behind the server clock; any order."
    )


# The ingestion fast path's parse of a batch (service.api.fastpath): the timestamp's checks in
# pydantic's own validator (a string only, inside [EARLIEST, LATEST) by its UTC instant) instead of
# Timestamp's two Python checks per row, which were 1.25 of 2.96 ms per 1000 rows. It accepts what
# ReadingBatchCreate accepts, with the same values, and refuses nothing that schema accepts with
# another answer: a body it refuses goes to the documented route, which answers as before
# (tests/service/test_fast_ingest.py).
FastTimestamp = Annotated[AwareDatetime, Field(strict=True, ge=EARLIEST, lt=LATEST)]


class FastReadingCreate(ReadingCreate):
    timestamp: FastTimestamp  # type: ignore[assignment]


class FastReadingBatchCreate(ReadingBatchCreate):
    readings: list[FastReadingCreate]  # type: ignore[assignment]


class ReadingPublic(ReadingBase):
    """A stored reading (timestamp in UTC)."""


class TrainingRunRef(BaseModel):
    """The building's pending training run (filled in by the training issue)."""

    id: str
    status: str


class ReadingCountsPublic(BaseModel):
    """How a request's readings changed the table."""

    inserted: int = Field(description="new timestamps")
    updated: int = Field(description="timestamps already stored with other values, now overwritten")
    unchanged: int = Field(description="timestamps already stored with the same values (no-op)")


class ReadingIngestPublic(ReadingCountsPublic):
    """How the batch changed the table."""

    model_config = ConfigDict(
        json_schema_extra={"examples": [{"inserted": 96, "updated": 0, "unchanged": 0, "training_run": None}]}
    )

    training_run: TrainingRunRef | None = None


class ReadingsPublic(BaseModel):
    """A page of readings ordered by time; ``next_start`` is the ``start`` of the next page, if any."""

    readings: list[ReadingPublic]
    next_start: Timestamp | None = None
