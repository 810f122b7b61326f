"""Read-only aggregates for the dashboard: the buildings overview and downsampled time series.

Time conventions (DESIGN.md): a reading at ``ts`` describes the 15-minute interval
ENDING at ``ts`` (``zone_temp_c`` is the instant value, the rest interval means); a
decision at ``ts`` controls the interval STARTING at ``ts``.

Downsampling buckets by time so that a summer of readings (~8,800 rows) reaches the
browser as at most ``max_points`` points per series: the bucket width is the
smallest multiple of 15 minutes that gives no more than ``max_points`` buckets over
the period; each bucket reports the mean of its rows (and, for the zone temperature,
the min and max, so a short excursion past the comfort band is not averaged away).
Empty buckets are left out (a gap in the data stays a gap in the chart).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from typing import Any

import numpy as np
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from service.domain import buildings as buildings_domain
from service.storage.models import ACTIVE_RUN_STATUSES, Building, Decision, ModelVersion, Reading, TrainingRun

STEP = timedelta(minutes=15)  # the service's grid
STEP_S = 900
RECENT = timedelta(days=1)  # "decisions in the last day" counts decisions served in this window
SOURCES = ("policy", "fallback")

READING_COLUMNS = (
    "zone_temp_c",
    "outdoor_temp_c",
    "solar_w_m2",
    "occupancy",
    "hvac_power_w",
    "supply_airflow_m3s",
)
DECISION_COLUMNS = ("supply_airflow_m3s", "setpoint_c", "hvac_power_w")


# --- overview -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class BuildingStatus:
    """One row of the buildings overview."""

    id: str
    name: str
    timezone: str
    status: str  # "ok" | "no_data" | "no_champion" | "stale" (first that applies, in that order)
    status_reason: str
    champion_version: int | None
    last_reading_at: datetime | None
    last_reading_age_s: float | None  # seconds between the latest reading's timestamp and now
    decisions_last_day: dict[str, int]  # source -> decisions served in the last 24 h (by served_at)
    training: str | None  # status of the building's queued or running training run, if any


def overview(
    session: Session,
    *,
    now: datetime,
    max_reading_age: timedelta,
    limit: int = 100,
    offset: int = 0,
) -> list[BuildingStatus]:
    """Summarise every building: status, champion version, last reading age, recent decisions by source."""
    found = buildings_domain.get_all(session, limit=limit, offset=offset)
    ids = [b.id for b in found]
    if not ids:
        return []
    champions = champion_versions(session, building_ids=ids)
    last = dict(
        session.execute(
            select(Reading.building_id, func.max(Reading.ts))
            .where(Reading.building_id.in_(ids))
            .group_by(Reading.building_id)
        ).all()
    )
    counts: dict[str, dict[str, int]] = {i: dict.fromkeys(SOURCES, 0) for i in ids}
    for building_id, source, n in session.execute(
        select(Decision.building_id, Decision.source, func.count())
        .where(Decision.building_id.in_(ids), Decision.served_at >= now - RECENT)
        .group_by(Decision.building_id, Decision.source)
    ):
        counts[building_id][source] = int(n)
    training = dict(
        session.execute(
            select(TrainingRun.building_id, TrainingRun.status).where(
                TrainingRun.building_id.in_(ids), TrainingRun.status.in_(ACTIVE_RUN_STATUSES)
            )
        ).all()
    )
    out = []
    for b in found:
        last_at = last.get(b.id)
        age = (now - last_at).total_seconds() if last_at is not None else None
        champion = champions.get(b.id)
        if last_at is None:
            status, reason = "no_data", "no readings yet"
        elif champion is None:
            status, reason = "no_champion", "no champion model: decisions come from the on-off fallback"
        elif age is not None and age > max_reading_age.total_seconds():
            status, reason = (
                "stale",
                f"latest reading older than {max_reading_age.total_seconds() / 60:g} min",
            )
        else:
            status, reason = "ok", "champion serving, readings current"
        out.append(
            BuildingStatus(
                id=b.id,
                name=b.name,
                timezone=b.timezone,
                status=status,
                status_reason=reason,
                champion_version=champion,
                last_reading_at=last_at,
                last_reading_age_s=age,
                decisions_last_day=counts[b.id],
                training=training.get(b.id),
            )
        )
    return out


def champion_versions(session: Session, *, building_ids: Sequence[str]) -> dict[str, int]:
    """Return building id -> champion model version, for the buildings that have one."""
    return dict(
        session.execute(
            select(ModelVersion.building_id, ModelVersion.version).where(
                ModelVersion.building_id.in_(building_ids), ModelVersion.status == "champion"
            )
        ).all()
    )


# --- time series --------------------------------------------------------------------------------


@dataclass
class Buckets:
    """Columnar, bucketed series: ``t`` and one list per value, all the same length."""

    t: list[datetime] = field(default_factory=list)
    n: list[int] = field(default_factory=list)  # rows in each bucket
    values: dict[str, list[Any]] = field(default_factory=dict)  # floats; *_count lists are ints


@dataclass
class Series:
    """Readings and decisions of one building over ``[start, end)``, bucketed by ``bucket_s``."""

    building_id: str
    start: datetime
    end: datetime
    bucket_s: int
    readings: Buckets
    decisions: Buckets
    raw_readings: int  # rows before downsampling
    raw_decisions: int


def bucket_seconds(span: timedelta, max_points: int) -> int:
    """Return the smallest multiple of 15 min giving at most ``max_points`` buckets over ``span``."""
    assert max_points >= 1, "max_points must be positive"
    steps = max(1, math.ceil(span.total_seconds() / STEP_S))
    return STEP_S * max(1, math.ceil(steps / max_points))


def default_period(session: Session, *, building_id: str, days: float = 7.0) -> tuple[datetime, datetime]:
    """Return the last ``days`` up to the latest reading (or up to now when there are none)."""
    last = session.execute(select(func.max(Reading.ts)).where(Reading.building_id == building_id)).scalar()
    end = (last + STEP) if last is not None else _floor(datetime.now(UTC)) + STEP
    return end - timedelta(days=days), end


def series(
    session: Session, *, building: Building, start: datetime, end: datetime, max_points: int
) -> Series:
    """Return the readings and decisions with ``start <= ts < end``, bucketed to at most ``max_points``."""
    bucket_s = bucket_seconds(end - start, max_points)
    r_rows = session.execute(
        select(Reading.ts, *[getattr(Reading, c) for c in READING_COLUMNS])
        .where(Reading.building_id == building.id, Reading.ts >= start, Reading.ts < end)
        .order_by(Reading.ts)
    ).all()
    d_rows = session.execute(
        select(Decision.ts, Decision.source, *[getattr(Decision, c) for c in DECISION_COLUMNS])
        .where(Decision.building_id == building.id, Decision.ts >= start, Decision.ts < end)
        .order_by(Decision.ts)
    ).all()
    comfort = buildings_domain.comfort_of(building)
    readings = _bucket(r_rows, READING_COLUMNS, start, bucket_s, minmax=("zone_temp_c",))
    if r_rows:
        # Comfort band per bucket, conservatively: occupied if any of its intervals was occupied.
        occupied = np.array([row[4] > 0 for row in r_rows], dtype=float)
        idx = _bucket_index([row[0] for row in r_rows], start, bucket_s)
        any_occ = _reduce(idx, occupied, np.maximum) > 0
        readings.values["comfort_lower_c"] = np.where(
            any_occ, comfort.occupied_lower_c, comfort.unoccupied_lower_c
        ).tolist()
        readings.values["comfort_upper_c"] = np.where(
            any_occ, comfort.occupied_upper_c, comfort.unoccupied_upper_c
        ).tolist()
    else:
        readings.values["comfort_lower_c"] = []
        readings.values["comfort_upper_c"] = []
    decisions = _bucket([(r[0], *r[2:]) for r in d_rows], DECISION_COLUMNS, start, bucket_s)
    for source in SOURCES:
        flags = np.array([r[1] == source for r in d_rows], dtype=float)
        idx = _bucket_index([r[0] for r in d_rows], start, bucket_s)
        decisions.values[f"{source}_count"] = [int(v) for v in _reduce(idx, flags, np.add)] if d_rows else []
    return Series(
        building_id=building.id,
        start=start,
        end=end,
        bucket_s=bucket_s,
        readings=readings,
        decisions=decisions,
        raw_readings=len(r_rows),
        raw_decisions=len(d_rows),
    )


def _floor(ts: datetime) -> datetime:
    return datetime.fromtimestamp(int(ts.timestamp()) // STEP_S * STEP_S, UTC)


def _bucket_index(ts: Sequence[datetime], start: datetime, bucket_s: int) -> np.ndarray:
    t0 = start.timestamp()
    return np.array([int((t.timestamp() - t0) // bucket_s) for t in ts], dtype=np.int64)


def _reduce(idx: np.ndarray, values: np.ndarray, ufunc: np.ufunc) -> np.ndarray:
    """Reduce ``values`` over runs of equal ``idx`` (sorted): one result per non-empty bucket."""
    starts = np.flatnonzero(np.r_[True, idx[1:] != idx[:-1]])
    return ufunc.reduceat(values, starts)


def _bucket(
    rows: Sequence[Sequence[object]],
    columns: Sequence[str],
    start: datetime,
    bucket_s: int,
    minmax: Sequence[str] = (),
) -> Buckets:
    """Bucket rows ``(ts, *values)`` ordered by ts: mean time and mean values per non-empty bucket."""
    out = Buckets(values={c: [] for c in columns})
    for c in minmax:
        out.values[f"{c}_min"] = []
        out.values[f"{c}_max"] = []
    if not rows:
        return out
    epoch = np.array([r[0].timestamp() for r in rows])  # type: ignore[attr-defined]
    idx = ((epoch - start.timestamp()) // bucket_s).astype(np.int64)
    starts = np.flatnonzero(np.r_[True, idx[1:] != idx[:-1]])
    counts = np.diff(np.r_[starts, len(rows)])
    mean_t = np.add.reduceat(epoch, starts) / counts
    out.t = [datetime.fromtimestamp(round(float(t)), UTC) for t in mean_t]
    out.n = [int(c) for c in counts]
    for j, c in enumerate(columns, start=1):
        v = np.array([r[j] for r in rows], dtype=float)
        out.values[c] = (np.add.reduceat(v, starts) / counts).tolist()
        if c in minmax:
            out.values[f"{c}_min"] = np.minimum.reduceat(v, starts).tolist()
            out.values[f"{c}_max"] = np.maximum.reduceat(v, starts).tolist()
    return out
