"""Sensor readings: batch rules, the idempotent bulk upsert, and queries.

A reading describes the 15-minute interval that ENDS at its timestamp (DESIGN.md):
``zone_temp_c`` is the zone air temperature at that instant, the other values are the
interval's means; ``hvac_power_w`` is thermal power delivered to the zone air,
+ heating / - cooling.

Ingestion is one transaction per batch: the batch is checked whole first (any bad
row rejects all of it), then the existing rows at the batch's timestamps are read
in one or a few SELECTs and the new / changed rows are written with one
executemany INSERT and one executemany UPDATE. A reading equal to the stored one
is a no-op, so re-posting a batch changes nothing; order does not matter.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import Protocol

from sqlalchemy import Connection, Table, bindparam, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from service.domain import buildings
from service.domain.errors import ErrorDetail, InvalidInputError
from service.storage import bulk
from service.storage.base import utcnow
from service.storage.db import begin_write
from service.storage.driver import DriverStatement
from service.storage.models import Reading

logger = logging.getLogger(__name__)

STEP = timedelta(minutes=15)  # the model's grid, dt = 0.25 h

# Physical range of each value, inclusive; a value outside is a sensor or unit error.
READING_RANGES: dict[str, tuple[float, float]] = {
    "zone_temp_c": (-30.0, 60.0),  # degC, zone air
    "outdoor_temp_c": (-60.0, 60.0),  # degC, dry bulb
    "solar_w_m2": (0.0, 1500.0),  # W/m2, global horizontal (solar constant ~1361)
    "occupancy": (0.0, 1.0),  # fraction of the design occupancy
    "hvac_power_w": (-100_000.0, 100_000.0),  # W delivered to the zone air, + heating / - cooling
    "supply_airflow_m3s": (0.0, 10.0),  # m3/s
}
VALUE_FIELDS: tuple[str, ...] = tuple(READING_RANGES)

# Existing rows are read with a PK range scan when the batch is dense in time, else by IN lists.
_IN_CHUNK = 500
_MAX_ATTEMPTS = 3  # a concurrent insert of the same new timestamp (Postgres) retries the batch


class ReadingLike(Protocol):
    """What ingestion needs of a reading (the API schema satisfies it)."""

    timestamp: datetime
    zone_temp_c: float
    outdoor_temp_c: float
    solar_w_m2: float
    occupancy: float
    hvac_power_w: float
    supply_airflow_m3s: float


@dataclass(frozen=True)
class IngestResult:
    """How a batch changed the table."""

    inserted: int
    updated: int
    unchanged: int


def is_on_grid(ts: datetime) -> bool:
    """Tell whether an aware timestamp lies on the 15-minute grid (of UTC; whole seconds)."""
    utc = ts if ts.tzinfo is UTC else ts.astimezone(UTC)
    return not (utc.microsecond or utc.second or utc.minute % 15)  # an hour is four steps from 00:00 UTC


def check_timestamps(
    timestamps: Sequence[datetime],
    *,
    latest_allowed: datetime | None = None,
    earliest_allowed: datetime | None = None,
    past_reason: str = "timestamp is too far in the past",
) -> list[datetime]:
    """Check a batch's timestamps (aware, on grid, not too far ahead or behind, unique); return them in UTC.

    ``None`` bounds are not checked. Raises InvalidInputError listing every bad row (``field`` "timestamp").
    """
    good = _all_good(timestamps, latest_allowed, earliest_allowed)
    if good is not None:
        return good
    return _check_row_by_row(timestamps, latest_allowed=latest_allowed, earliest_allowed=earliest_allowed,
                             past_reason=past_reason)


def _check_row_by_row(
    timestamps: Sequence[datetime], *, latest_allowed: datetime | None, earliest_allowed: datetime | None,
    past_reason: str,
) -> list[datetime]:
    """:func:`check_timestamps` one row at a time, naming every bad row."""
    details: list[ErrorDetail] = []
    seen: dict[datetime, int] = {}
    out: list[datetime] = []
    for row, ts in enumerate(timestamps):
        if ts.tzinfo is None or ts.utcoffset() is None:
            details.append(ErrorDetail(row=row, field="timestamp", reason="timestamp must be timezone-aware"))
            out.append(ts)
            continue
        ts = ts.astimezone(UTC)
        out.append(ts)
        if not is_on_grid(ts):
            details.append(
                ErrorDetail(
                    row=row,
                    field="timestamp",
                    reason="timestamp must be on the 15-minute grid (minute 00/15/30/45, zero seconds)",
                )
            )
        elif latest_allowed is not None and ts > latest_allowed:
            details.append(
                ErrorDetail(row=row, field="timestamp", reason="timestamp is too far in the future")
            )
        elif earliest_allowed is not None and ts < earliest_allowed:
            details.append(ErrorDetail(row=row, field="timestamp", reason=past_reason))
        first = seen.setdefault(ts, row)
        if first != row:
            details.append(
                ErrorDetail(
                    row=row, field="timestamp", reason=f"duplicate timestamp in batch (same as row {first})"
                )
            )
    if details:
        raise InvalidInputError(f"{len(details)} invalid row(s) in batch; nothing was written", details)
    return out


def _all_good(
    timestamps: Sequence[datetime], latest_allowed: datetime | None, earliest_allowed: datetime | None
) -> list[datetime] | None:
    """:func:`check_timestamps`' answer for a batch that passes every check (the usual one), checked on
    the UTC values in a few passes over the batch (a third of the row-by-row checks' time); None for
    any other batch (the row-by-row checks then name every bad row)."""
    if any(ts.utcoffset() is None for ts in timestamps):  # naive (or a tzinfo without an offset)
        return None
    utc = [ts.astimezone(UTC) for ts in timestamps]
    # On the UTC grid; unique instants; within the bounds (exact comparisons of aware datetimes).
    if not all(map(is_on_grid, utc)) or len(set(utc)) != len(utc):
        return None
    if utc and ((latest_allowed is not None and max(utc) > latest_allowed)
                or (earliest_allowed is not None and min(utc) < earliest_allowed)):
        return None
    return utc


def _past_reason(max_past: timedelta | None) -> str:
    """Return the 422 reason of a reading older than ``max_past`` (MODNN_MAX_PAST_DAYS)."""
    if max_past is None:
        return "timestamp is too far in the past"
    days = max_past.total_seconds() / 86400
    return f"timestamp is more than {days:g} days before the server time (MODNN_MAX_PAST_DAYS)"


def check_values(readings: Sequence[object], *, fields: Sequence[str] = VALUE_FIELDS, what: str = "batch") -> None:
    """Check every value of ``fields`` is a finite number within :data:`READING_RANGES`; raise InvalidInputError."""
    details: list[ErrorDetail] = []
    for row, reading in enumerate(readings):
        for field in fields:
            low, high = READING_RANGES[field]
            value = getattr(reading, field)
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
                details.append(ErrorDetail(row=row, field=field, reason="must be a finite number"))
            elif not low <= value <= high:
                details.append(
                    ErrorDetail(row=row, field=field, reason=f"must be within [{low:g}, {high:g}]")
                )
    if details:
        raise InvalidInputError(f"{len(details)} invalid value(s) in {what}; nothing was written", details)


def ingest(
    session: Session,
    *,
    building_id: str,
    readings: Sequence[ReadingLike],
    now: datetime | None = None,
    max_future: timedelta = timedelta(hours=24),
    max_past: timedelta | None = None,
    values_checked: bool = False,
    token_hash: str | None = None,
) -> IngestResult:
    """Upsert a batch of readings atomically and idempotently; return the counts.

    A timestamp more than ``max_future`` after ``now``, or more than ``max_past`` before it
    (``None``: no lower bound, the default), rejects the batch. ``values_checked=True`` skips
    :func:`check_values` when the caller (the API schema) has already enforced finiteness and
    the ranges. ``token_hash``: the gateway token the request was authorised by without the
    database (a cache), checked in the write transaction (:func:`buildings.token_is_current`):
    no longer the building's, nothing is written and ``buildings.TokenNotCurrentError`` is raised.
    """
    now = now or utcnow()
    stamps = check_timestamps(
        [r.timestamp for r in readings],
        latest_allowed=now + max_future,
        earliest_allowed=None if max_past is None else now - max_past,
        past_reason=_past_reason(max_past),
    )
    if not values_checked:
        check_values(readings)
    incoming: dict[datetime, tuple[float, ...]] = {
        ts: (
            float(r.zone_temp_c),
            float(r.outdoor_temp_c),
            float(r.solar_w_m2),
            float(r.occupancy),
            float(r.hvac_power_w),
            float(r.supply_airflow_m3s),
        )
        for ts, r in zip(stamps, readings, strict=True)
    }
    table: Table = Reading.__table__  # type: ignore[assignment]
    for attempt in range(1, _MAX_ATTEMPTS + 1):
        try:
            result = _upsert(session, table, building_id, incoming, now, token_hash)
            session.commit()
            return result
        except buildings.TokenNotCurrentError:
            session.rollback()
            raise
        except IntegrityError:
            session.rollback()
            if attempt == _MAX_ATTEMPTS:
                raise
            logger.info(
                "readings batch for %s raced a concurrent insert; retrying (%d)", building_id, attempt
            )
    raise AssertionError("unreachable")


_KEY = ("ts",)


def _upsert(
    session: Session,
    table: Table,
    building_id: str,
    incoming: dict[datetime, tuple[float, ...]],
    now: datetime,
    token_hash: str | None = None,
) -> IngestResult:
    connection = begin_write(session)
    if token_hash is not None and not buildings.token_is_current(connection, building_id=building_id, token_hash=token_hash):
        raise buildings.TokenNotCurrentError(building_id)
    existing = _existing_values(connection, table, building_id, list(incoming))
    inserts: list[tuple[object, ...]] = []
    updates: list[tuple[object, ...]] = []
    unchanged = 0
    for ts, values in incoming.items():
        old = existing.get(ts)
        if old is None:
            inserts.append((ts, *values))
        elif old == values:
            unchanged += 1
        else:
            updates.append((ts, *values))
    # Driver-level bulk statements: SQLAlchemy's per-row parameter handling costs more than
    # the database work here (see service/storage/bulk.py).
    bulk.insert_rows(
        connection,
        table,
        (*_KEY, *VALUE_FIELDS),
        inserts,
        constants={"building_id": building_id, "created_at": now, "updated_at": now},
    )
    bulk.update_rows(
        connection,
        table,
        _KEY,
        VALUE_FIELDS,
        updates,
        key_constants={"building_id": building_id},
        value_constants={"updated_at": now},
    )
    return IngestResult(inserted=len(inserts), updated=len(updates), unchanged=unchanged)


_COLUMNS = (Reading.ts, *(getattr(Reading, name) for name in VALUE_FIELDS))
# The stored rows of a dense batch's time range: one primary-key range scan, on the driver's cursor.
_EXISTING_RANGE = DriverStatement(
    select(*_COLUMNS).where(
        Reading.building_id == bindparam("building_id"), Reading.ts >= bindparam("low"), Reading.ts <= bindparam("high")
    )
)


def _existing_values(
    connection: Connection, table: Table, building_id: str, stamps: list[datetime]
) -> dict[datetime, tuple[float, ...]]:
    if not stamps:
        return {}
    low, high = min(stamps), max(stamps)
    if (high - low) / STEP <= 4 * len(stamps):
        # Dense batch (the usual case): one PK range scan.
        rows = _EXISTING_RANGE.rows(connection, {"building_id": building_id, "low": low, "high": high}, typed=True)
    else:
        base = select(*(table.c[c.key] for c in _COLUMNS)).where(table.c.building_id == building_id)
        rows = [
            tuple(row)
            for i in range(0, len(stamps), _IN_CHUNK)
            for row in connection.execute(base.where(table.c.ts.in_(stamps[i : i + _IN_CHUNK])))
        ]
    wanted = set(stamps)
    return {row[0]: tuple(row[1:]) for row in rows if row[0] in wanted}


def get_all(
    session: Session,
    *,
    building_id: str,
    start: datetime | None = None,
    end: datetime | None = None,
    limit: int = 1000,
) -> Sequence[Reading]:
    """Return readings with ``start <= ts < end``, ordered by time, at most ``limit``."""
    stmt = select(Reading).where(Reading.building_id == building_id)
    if start is not None:
        stmt = stmt.where(Reading.ts >= start)
    if end is not None:
        stmt = stmt.where(Reading.ts < end)
    return session.scalars(stmt.order_by(Reading.ts).limit(limit)).all()


def get_latest(session: Session, *, building_id: str) -> Reading | None:
    """Return the building's most recent reading, or None."""
    stmt = select(Reading).where(Reading.building_id == building_id).order_by(Reading.ts.desc()).limit(1)
    return session.scalars(stmt).first()
