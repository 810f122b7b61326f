"""Weather forecasts: issues of points stored with their ``issued_at``; the latest issue wins.

A point at ``ts`` has the same meaning as a reading at ``ts``: the outdoor
temperature and solar irradiance (global horizontal) of the 15-minute interval
ending at ``ts``. Posting the same issue again is idempotent; a later issue
supersedes earlier ones for the timestamps it covers, and older issues stay
stored (``as_of`` replays what was known at a given time) within the retention:
when an issue is stored, the building's points more than ``keep_days``
(MODNN_FORECAST_KEEP_DAYS) before its latest READING are deleted in the same
transaction. The anchor is the measured data, not the issue or the server
clock, so neither a bogus far-future issue nor simulated time (the testbed's
2017) can wipe the forecasts a decision needs. Hourly day-ahead issues are
~170 MiB per building-year on Postgres kept forever; 14 days keep ~32k points.

The winners are also kept in ``forecast_latest`` (one row per building and ``ts``: the point of the
latest ``issued_at``), exact in the same transaction as every write to ``forecast_points``: storing an
issue upserts its new or changed points there unless a later issue already holds the timestamp, the
retention deletes the same ``ts`` range, and deleting a building cascades to both. The decision path
(:func:`winning_weather`) reads its horizon from it: one primary-key range of 96 rows, whatever number
of overlapping issues is stored.
"""

from __future__ import annotations

import logging
import random
import time
from collections.abc import Sequence
from datetime import UTC, datetime, timedelta
from typing import Any, Protocol

from sqlalchemy import Connection, Table, Text, and_, bindparam, cast, delete, func, literal_column, select
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.dialects.postgresql import distinct_on as postgresql_distinct_on
from sqlalchemy.exc import DBAPIError, IntegrityError
from sqlalchemy.orm import Session

from service.domain import buildings, readings
from service.domain.errors import ErrorDetail, InvalidInputError
from service.domain.readings import IngestResult, check_timestamps
from service.storage import bulk
from service.storage.base import utcnow
from service.storage.db import begin_write
from service.storage.driver import DriverStatement
from service.storage.models import ForecastLatest, ForecastPoint, Reading

logger = logging.getLogger(__name__)

FORECAST_FIELDS: tuple[str, ...] = ("outdoor_temp_c", "solar_w_m2")
MAX_RANGE = timedelta(days=31)  # longest range one GET may ask for (~3000 points)
_MAX_ATTEMPTS = 6
# Postgres deadlock_detected, serialization_failure: the transaction is rolled back whole and retried.
# A building's forecast writes queue on _BUILDING_FORECAST_LOCK, so two of them never interleave; the
# retry is for what else could (a DELETE of the building, a future writer that does not take the lock).
_RETRY_SQLSTATES = frozenset({"40P01", "40001"})
# Postgres: a transaction-scoped advisory lock per building, taken first by every forecast write. Without
# it, one issue's retention deletes (forecast_points then forecast_latest, each in its scan order) could
# interleave with another issue's upsert or retention and deadlock, several times in a row under load.
# The key space (first argument) is this module's; a hash collision only queues two buildings' issues.
_FORECAST_LOCK_SPACE = 0x466F7263  # "Forc"
_BUILDING_FORECAST_LOCK = DriverStatement(
    select(func.pg_advisory_xact_lock(literal_column(str(_FORECAST_LOCK_SPACE)),
                                      func.hashtext(cast(bindparam("building_id"), Text))))
)


class ForecastPointLike(Protocol):
    """What forecast ingestion needs of a point (the API schema satisfies it)."""

    timestamp: datetime
    outdoor_temp_c: float
    solar_w_m2: float


def ingest(
    session: Session,
    *,
    building_id: str,
    issued_at: datetime,
    points: Sequence[ForecastPointLike],
    values_checked: bool = False,
    keep_days: float = 0.0,
    token_hash: str | None = None,
) -> IngestResult:
    """Store one forecast issue atomically and idempotently; return the counts.

    ``keep_days`` > 0: also delete the building's points older than its latest reading minus that many
    days (module docstring); 0 keeps everything. ``token_hash``: as for readings (``readings.ingest``),
    checked in the write transaction; no longer the building's, nothing is written
    (``buildings.TokenNotCurrentError``).
    """
    if issued_at.tzinfo is None or issued_at.utcoffset() is None:
        raise InvalidInputError(
            "issued_at must be timezone-aware",
            [ErrorDetail(field="issued_at", reason="must be timezone-aware")],
        )
    issued_at = issued_at.astimezone(UTC)
    stamps = check_timestamps([p.timestamp for p in points])
    if not values_checked:
        _check_values(points)
    incoming = {ts: (p.outdoor_temp_c, p.solar_w_m2) for ts, p in zip(stamps, points, strict=True)}
    table: Table = ForecastPoint.__table__  # type: ignore[assignment]
    for attempt in range(1, _MAX_ATTEMPTS + 1):
        try:
            result = _upsert(session, table, building_id, issued_at, incoming, token_hash)
            if keep_days > 0:
                prune(session, building_id=building_id, keep_days=keep_days)
            session.commit()
            return result
        except buildings.TokenNotCurrentError:
            session.rollback()
            raise
        except DBAPIError as exc:
            session.rollback()
            sqlstate = getattr(exc.orig, "sqlstate", None)
            retry = isinstance(exc, IntegrityError) or sqlstate in _RETRY_SQLSTATES
            if not retry or attempt == _MAX_ATTEMPTS:
                raise
            logger.info("forecast issue for %s raced a concurrent write (%s); retrying (%d)",
                        building_id, sqlstate or type(exc).__name__, attempt)
            # A short random pause, so two transactions that collided do not collide again in step.
            time.sleep(random.uniform(0.0, 0.01 * attempt))
    raise AssertionError("unreachable")


# The retention's read: the building's latest reading and its earliest stored forecast point (each one
# seek of a primary key). forecast_latest holds no timestamp forecast_points does not (module
# docstring), so when no point is older than the cutoff neither table has anything to delete.
_BUILDING = bindparam("building_id")
_PRUNE_STATE = DriverStatement(
    select(
        select(func.max(Reading.ts)).where(Reading.building_id == _BUILDING).scalar_subquery().label("latest_reading"),
        select(func.min(ForecastPoint.ts)).where(ForecastPoint.building_id == _BUILDING).scalar_subquery().label("first_point"),
    )
)
_PRUNE_POINTS = delete(ForecastPoint.__table__).where(  # type: ignore[arg-type]
    ForecastPoint.__table__.c.building_id == _BUILDING, ForecastPoint.__table__.c.ts < bindparam("cutoff")
)
_PRUNE_LATEST = delete(ForecastLatest.__table__).where(  # type: ignore[arg-type]
    ForecastLatest.__table__.c.building_id == _BUILDING, ForecastLatest.__table__.c.ts < bindparam("cutoff")
)


def prune(session: Session, *, building_id: str, keep_days: float) -> int:
    """Delete the building's forecast points with ``ts`` more than ``keep_days`` before its latest reading,
    and their winners in ``forecast_latest``; return how many points (0 without readings). Runs in the
    caller's transaction: it does not commit. One read when there is nothing to delete (the usual
    issue: an hour's points fall out of the window every hour, 4 of them per issue)."""
    connection = session.connection()
    ((latest, first_point),) = _PRUNE_STATE.rows(connection, {"building_id": building_id}, typed=True)
    if latest is None or first_point is None:
        return 0
    cutoff = latest - timedelta(days=keep_days)
    if first_point >= cutoff:
        return 0
    params = {"building_id": building_id, "cutoff": cutoff}
    result = connection.execute(_PRUNE_POINTS, params)
    connection.execute(_PRUNE_LATEST, params)
    return int(result.rowcount or 0)


def _check_values(points: Sequence[ForecastPointLike]) -> None:
    readings.check_values(points, fields=FORECAST_FIELDS, what="forecast")


def _upsert(
    session: Session,
    table: Table,
    building_id: str,
    issued_at: datetime,
    incoming: dict[datetime, tuple[float, float]],
    token_hash: str | None = None,
) -> IngestResult:
    connection = begin_write(session)
    if connection.dialect.name == "postgresql":
        _BUILDING_FORECAST_LOCK.rows(connection, {"building_id": building_id})
    if token_hash is not None and not buildings.token_is_current(connection, building_id=building_id, token_hash=token_hash):
        raise buildings.TokenNotCurrentError(building_id)
    existing = _stored_points(connection, building_id, issued_at, incoming) if incoming else {}
    now = utcnow()
    inserts: list[tuple[object, ...]] = []
    updates: list[tuple[object, ...]] = []
    unchanged = 0
    changed: list[datetime] = []  # inserted or updated: where forecast_latest may change
    for ts, (outdoor, solar) in incoming.items():
        old = existing.get(ts)
        if old is not None and old == (outdoor, solar):
            unchanged += 1
            continue
        changed.append(ts)
        if old is None:
            inserts.append((ts, float(outdoor), float(solar)))
        else:
            updates.append((ts, float(outdoor), float(solar)))
    # Driver-level bulk statements (service/storage/bulk.py), as for readings.
    bulk.insert_rows(
        connection,
        table,
        ("ts", *FORECAST_FIELDS),
        inserts,
        constants={"building_id": building_id, "issued_at": issued_at, "created_at": now},
    )
    bulk.update_rows(
        connection,
        table,
        ("ts",),
        FORECAST_FIELDS,
        updates,
        key_constants={"building_id": building_id, "issued_at": issued_at},
    )
    if changed:
        # forecast_latest changes only where forecast_points did (an unchanged point's winner is already
        # right): the issue's points between the first and the last changed one, as just written.
        connection.execute(
            latest_upsert_statement(connection.dialect.name),
            {"building_id": building_id, "issued_at": issued_at, "lo": min(changed), "hi": max(changed)},
        )
    return IngestResult(inserted=len(inserts), updated=len(updates), unchanged=unchanged)


# The winners of a time range won by this issue or a later one (forecast_latest's primary-key range):
# (ts, whether this issue is the winner, the winner's values).
_ISSUE_OR_LATER = bindparam("issued_at")
_WINNING_FROM = DriverStatement(
    select(
        ForecastLatest.ts,
        (ForecastLatest.issued_at == _ISSUE_OR_LATER).label("this_issue"),
        ForecastLatest.outdoor_temp_c,
        ForecastLatest.solar_w_m2,
    ).where(
        ForecastLatest.building_id == bindparam("building_id"),
        ForecastLatest.ts >= bindparam("lo"),
        ForecastLatest.ts <= bindparam("hi"),
        ForecastLatest.issued_at >= _ISSUE_OR_LATER,
    )
)
_IN_CHUNK = 500


def _stored_points(
    connection: Connection, building_id: str, issued_at: datetime, incoming: dict[datetime, tuple[float, float]]
) -> dict[datetime, tuple[float, ...]]:
    """The issue's stored values at the incoming timestamps, by timestamp.

    Found through the winners: a stored point of the issue at ``ts`` means a winner of that issue or a
    later one there (a winner is only replaced by a later issue, and the retention deletes both tables'
    rows below the same cutoff). So only timestamps won by this issue or a later one are looked at: a
    winner of this issue holds its values; where a later issue wins (this one posted late)
    forecast_points is read, one seek a timestamp. A new hourly issue finds none: one range of 96
    winners, no row back. (forecast_points' range holds every overlapping issue's points, ~2,300
    for hourly day-ahead issues.)
    """
    rows = _WINNING_FROM.rows(
        connection, {"building_id": building_id, "issued_at": issued_at, "lo": min(incoming), "hi": max(incoming)},
        typed=True,
    )
    existing: dict[datetime, tuple[float, ...]] = {}
    later: list[datetime] = []
    for ts, this_issue, outdoor, solar in rows:
        if ts not in incoming:
            continue
        if this_issue:
            existing[ts] = (outdoor, solar)
        else:
            later.append(ts)
    points: Table = ForecastPoint.__table__  # type: ignore[assignment]
    base = select(points.c.ts, points.c.outdoor_temp_c, points.c.solar_w_m2).where(
        points.c.building_id == building_id, points.c.issued_at == issued_at
    )
    for i in range(0, len(later), _IN_CHUNK):
        for row in connection.execute(base.where(points.c.ts.in_(later[i : i + _IN_CHUNK]))):
            existing[row[0]] = (row[1], row[2])
    return existing


_LATEST_UPSERT: dict[str, Any] = {}


def latest_upsert_statement(dialect: str) -> Any:
    """The upsert of one issue's points into ``forecast_latest``, built once per dialect, with bound
    parameters ``building_id``, ``issued_at``, ``lo``, ``hi``: the issue's stored points with
    ``lo <= ts <= hi`` (read back from ``forecast_points`` in the writing transaction, by ``ts``).

    ``INSERT ... SELECT ... ON CONFLICT (building_id, ts) DO UPDATE SET issued_at, outdoor_temp_c,
    solar_w_m2 = excluded.* WHERE`` the point's issue is later than the winner's, or the same issue with
    other values (i.e. ``excluded.issued_at >= forecast_latest.issued_at`` without rewriting identical
    rows: the range may hold the issue's unchanged points too). So a corrected re-post of the winning
    issue updates it, an older issue posted late never replaces a newer winner. On Postgres the conflict
    arm locks the row and evaluates the WHERE on its latest committed version, so two issues stored at
    once end with the later one's points whichever commits first (``ingest`` also queues a building's
    forecast writes on one lock, so they do not interleave; the rows are taken in ``ts`` order).
    One statement instead of one upsert per point: about half the time for a 96-point issue on either
    backend.
    """
    stmt = _LATEST_UPSERT.get(dialect)
    if stmt is not None:
        return stmt
    latest: Table = ForecastLatest.__table__  # type: ignore[assignment]
    points: Table = ForecastPoint.__table__  # type: ignore[assignment]
    base: Any
    if dialect == "postgresql":
        base = postgresql.insert(latest)
    elif dialect == "sqlite":
        base = sqlite.insert(latest)
    else:
        raise NotImplementedError(f"forecast_latest upsert on {dialect!r}: SQLite and Postgres only")
    cols = ("building_id", "ts", "issued_at", "outdoor_temp_c", "solar_w_m2")
    source = (
        select(*(points.c[c] for c in cols))
        .where(
            points.c.building_id == bindparam("building_id"),
            points.c.issued_at == bindparam("issued_at"),
            points.c.ts >= bindparam("lo"),
            points.c.ts <= bindparam("hi"),
        )
        .order_by(points.c.ts)
    )
    base = base.from_select(cols, source)
    stmt = base.on_conflict_do_update(
        index_elements=[latest.c.building_id, latest.c.ts],
        set_={
            "issued_at": base.excluded.issued_at,
            "outdoor_temp_c": base.excluded.outdoor_temp_c,
            "solar_w_m2": base.excluded.solar_w_m2,
        },
        where=(base.excluded.issued_at > latest.c.issued_at)
        | ((base.excluded.issued_at == latest.c.issued_at)
           & ((base.excluded.outdoor_temp_c != latest.c.outdoor_temp_c)
              | (base.excluded.solar_w_m2 != latest.c.solar_w_m2))),
    )
    _LATEST_UPSERT[dialect] = stmt
    return stmt


def get_forecast(
    session: Session,
    *,
    building_id: str,
    start: datetime,
    end: datetime,
    as_of: datetime | None = None,
) -> Sequence[ForecastPoint]:
    """Return the winning point per timestamp in ``start <= ts < end`` (latest ``issued_at``), by time.

    With ``as_of``, only issues with ``issued_at <= as_of`` compete (what was known then).
    """
    stmt = winners_statement(session.get_bind().dialect.name, "points", as_of=as_of is not None)
    params = {"building_id": building_id, "start": start, "end": end, "as_of": as_of}
    return session.scalars(stmt, params).all()


# The winners of a range, with bound parameters ``building_id``, ``start`` (inclusive), ``end``
# (exclusive): the one statement of it, here and in the decision's combined read
# (service.domain.decisions). Built once (statement construction would run on every request).
LATEST_WEATHER_WHERE = (
    ForecastLatest.building_id == bindparam("building_id"),
    ForecastLatest.ts >= bindparam("start"),
    ForecastLatest.ts < bindparam("end"),
)
_LATEST_WEATHER = (
    select(ForecastLatest.ts, ForecastLatest.outdoor_temp_c, ForecastLatest.solar_w_m2)
    .where(*LATEST_WEATHER_WHERE)
    .order_by(ForecastLatest.ts)
)


def winning_weather(session: Session, *, building_id: str, start: datetime, end: datetime) -> Sequence[Any]:
    """The rows ``(ts, outdoor_temp_c, solar_w_m2)`` of :func:`get_forecast` (latest issue wins), as plain
    rows by time: what the decision path reads on every request.

    One primary-key range of ``forecast_latest`` (the maintained winners, module docstring): 96 rows for
    a day-ahead horizon, however many issues overlap it; the winners query over ``forecast_points``
    (:func:`winners_statement`, the reference query) reads every stored point of the range, ~1200 with
    hourly day-ahead issues (``python -m benchmarks.forecast_read_bench`` compares the two). Run on
    the session's connection (Core rows, not the ORM's row loading): it does
    not autoflush, and nothing the decision path holds pending could change these rows.
    """
    params = {"building_id": building_id, "start": start, "end": end}
    return session.connection().execute(_LATEST_WEATHER, params).all()  # type: ignore[no-any-return]


_WINNERS: dict[tuple[str, str, bool], Any] = {}


def winners_statement(dialect: str, what: str, *, as_of: bool) -> Any:
    """The query of the winning point per timestamp, with bound parameters ``building_id``, ``start``,
    ``end`` (and ``as_of``), built once per (dialect, ``what``, as_of): ``what`` "points" selects whole
    ForecastPoint rows (the forecasts endpoint, :func:`get_forecast`), "weather" the plain
    ``(ts, outdoor_temp_c, solar_w_m2)``. The decision path does not run it: :func:`winning_weather`
    reads the maintained ``forecast_latest``; the "weather" form stays as the reference the tests check
    that table against (and the benchmark's "before"). It reads every stored point in the range, not
    only the winners: with hourly day-ahead issues ~1200 points for a 96-step range.

    Postgres: one pass over the key range, DISTINCT ON ts in (ts, issued_at DESC) order. The self-join's
    plan there depends on the table's statistics: right after a forecast history was posted (no
    ANALYZE yet, rows estimated at 1) it runs as a nested loop re-aggregating the range per outer row,
    hundreds of times slower; DISTINCT ON does not depend on the statistics. SQLite: the self-join
    with the time range on BOTH sides; without it on the outer side SQLite scans every point of the
    building to join the 96 winners.
    """
    key = (dialect, what, as_of)
    stmt = _WINNERS.get(key)
    if stmt is not None:
        return stmt
    entities: tuple[Any, ...] = (
        (ForecastPoint,) if what == "points"
        else (ForecastPoint.ts, ForecastPoint.outdoor_temp_c, ForecastPoint.solar_w_m2)
    )
    in_range = (
        ForecastPoint.building_id == bindparam("building_id"),
        ForecastPoint.ts >= bindparam("start"),
        ForecastPoint.ts < bindparam("end"),
    )
    known = (ForecastPoint.issued_at <= bindparam("as_of"),) if as_of else ()
    if dialect == "postgresql":
        stmt = (
            select(*entities)
            .where(*in_range, *known)
            .ext(postgresql_distinct_on(ForecastPoint.ts))
            .order_by(ForecastPoint.ts, ForecastPoint.issued_at.desc())
        )
    else:
        latest = (
            select(ForecastPoint.ts.label("ts"), func.max(ForecastPoint.issued_at).label("issued_at"))
            .where(*in_range, *known)
            .group_by(ForecastPoint.ts)
            .subquery()
        )
        stmt = (
            select(*entities)
            .join(latest, and_(ForecastPoint.ts == latest.c.ts, ForecastPoint.issued_at == latest.c.issued_at))
            .where(*in_range)
            .order_by(ForecastPoint.ts)
        )
    _WINNERS[key] = stmt
    return stmt
