"""Dashboard aggregates: the buildings overview and downsampled readings/decisions series."""

from __future__ import annotations

from datetime import datetime

from pydantic import BaseModel, Field

from service.dashboard import views


class DecisionCounts(BaseModel):
    """Decisions served in the last 24 h, by source."""

    policy: int = 0
    fallback: int = 0


class BuildingStatusPublic(BaseModel):
    """One building in the overview."""

    id: str
    name: str
    timezone: str
    status: str = Field(
        description="ok | no_data | no_champion | stale (the first that applies, in that order)",
        examples=["ok"],
    )
    status_reason: str
    champion_version: int | None = Field(description="null when the building has no champion")
    last_reading_at: datetime | None = Field(description="timestamp of the latest reading (UTC)")
    last_reading_age_s: float | None = Field(description="seconds from the latest reading to now")
    decisions_last_day: DecisionCounts
    training: str | None = Field(description="queued | running while a training run is active, else null")

    @classmethod
    def from_view(cls, s: views.BuildingStatus) -> BuildingStatusPublic:
        """Build the public view of an overview row."""
        return cls(
            id=s.id,
            name=s.name,
            timezone=s.timezone,
            status=s.status,
            status_reason=s.status_reason,
            champion_version=s.champion_version,
            last_reading_at=s.last_reading_at,
            last_reading_age_s=s.last_reading_age_s,
            decisions_last_day=DecisionCounts(**s.decisions_last_day),
            training=s.training,
        )


class OverviewPublic(BaseModel):
    """Every building's status, as of ``generated_at``."""

    generated_at: datetime
    buildings: list[BuildingStatusPublic]


class ReadingBucketsPublic(BaseModel):
    """Bucketed readings, columnar: entry i of every list is bucket i.

    ``t`` is the mean timestamp of the bucket's readings (a reading describes the
    interval ending at its timestamp); values are bucket means, ``zone_temp_c_min/max``
    the extremes; ``comfort_*`` the band (occupied if any interval in the bucket was).
    """

    t: list[datetime]
    n: list[int] = Field(description="readings in each bucket")
    zone_temp_c: list[float]
    zone_temp_c_min: list[float]
    zone_temp_c_max: list[float]
    outdoor_temp_c: list[float]
    solar_w_m2: list[float]
    occupancy: list[float]
    hvac_power_w: list[float] = Field(description="W delivered to the zone air, + heating / - cooling")
    supply_airflow_m3s: list[float]
    comfort_lower_c: list[float]
    comfort_upper_c: list[float]


class DecisionBucketsPublic(BaseModel):
    """Bucketed stored decisions, columnar; ``t`` is the mean start of the controlled intervals."""

    t: list[datetime]
    n: list[int] = Field(description="decisions in each bucket")
    supply_airflow_m3s: list[float]
    setpoint_c: list[float]
    hvac_power_w: list[float]
    policy_count: list[int]
    fallback_count: list[int]


class SeriesPublic(BaseModel):
    """Readings and decisions over ``start <= timestamp < end``, at most ``max_points`` buckets each."""

    building_id: str
    start: datetime
    end: datetime
    bucket_s: int = Field(description="bucket width in seconds (a multiple of 900)")
    raw_readings: int
    raw_decisions: int
    readings: ReadingBucketsPublic
    decisions: DecisionBucketsPublic

    @classmethod
    def from_view(cls, s: views.Series) -> SeriesPublic:
        """Build the public view of a bucketed series."""
        return cls(
            building_id=s.building_id,
            start=s.start,
            end=s.end,
            bucket_s=s.bucket_s,
            raw_readings=s.raw_readings,
            raw_decisions=s.raw_decisions,
            readings=ReadingBucketsPublic(t=s.readings.t, n=s.readings.n, **s.readings.values),
            decisions=DecisionBucketsPublic(t=s.decisions.t, n=s.decisions.n, **s.decisions.values),
        )
