"""storage.driver: a Core statement run on the DBAPI cursor gives what SQLAlchemy gives, on both backends."""

from __future__ import annotations

import random
from datetime import UTC, datetime, timedelta

import pytest
from sqlalchemy import bindparam, event, literal, select, union_all
from sqlalchemy.exc import DBAPIError

from service.api.errors import is_database_unavailable
from service.domain import buildings, decisions
from service.storage.driver import DriverStatement, epoch_seconds
from service.storage.models import ForecastLatest, Reading
from tests.conftest import T0, readings_series


def _post(client, b, rows) -> None:
    r = client.post(b.url("/readings"), json={"readings": rows}, headers=b.headers)
    assert r.status_code == 200, r.text


def test_rows_equal_the_core_execution_with_literals_and_repeated_params(client, make_building, session) -> None:
    b = make_building()
    _post(client, b, readings_series(96, start=T0 + timedelta(minutes=15)))
    stmt = union_all(
        select(literal(0).label("kind"), Reading.ts, Reading.zone_temp_c).where(
            Reading.building_id == bindparam("building_id"), Reading.ts > bindparam("since")
        ),
        select(literal(1), Reading.ts, Reading.outdoor_temp_c).where(
            Reading.building_id == bindparam("building_id"), Reading.ts <= bindparam("since")
        ),
    )
    params = {"building_id": b.id, "since": T0 + timedelta(hours=12)}
    core = sorted(tuple(r) for r in session.execute(stmt, params).all())
    driver = DriverStatement(stmt).rows(session.connection(), params)
    # Same values; the driver's timestamps come as the driver gives them (SQLite: the stored text).
    as_core = sorted(
        (k, ts if isinstance(ts, datetime) else datetime.fromisoformat(ts + "+00:00"), v) for k, ts, v in driver
    )
    assert [(k, ts.astimezone(UTC), v) for k, ts, v in as_core] == core
    assert len(core) == 96 and {k for k, _, _ in core} == {0, 1}


def test_epoch_seconds_are_exact_on_the_grid(client, make_building, session) -> None:
    b = make_building()
    rng = random.Random(7)
    start = datetime(1999, 12, 31, 23, 45, tzinfo=UTC) + timedelta(minutes=15 * rng.randrange(400_000))
    rows = readings_series(8, start=start)
    _post(client, b, rows)
    got = DriverStatement(
        select(epoch_seconds(Reading.ts)).where(Reading.building_id == bindparam("b")).order_by(Reading.ts)
    ).rows(session.connection(), {"b": b.id})
    assert [float(s) for (s,) in got] == [datetime.fromisoformat(r["timestamp"]).timestamp() for r in rows]


def test_cursor_events_see_the_statement(session, engine) -> None:
    seen: list[str] = []

    def listen(conn, cursor, statement, parameters, context, executemany):
        seen.append(statement)

    connection = session.connection()  # its BEGIN (SQLite) before listening
    event.listen(engine, "before_cursor_execute", listen)
    try:
        DriverStatement(select(ForecastLatest.ts).where(ForecastLatest.building_id == bindparam("b"))).rows(
            connection, {"b": "nobody"}
        )
    finally:
        event.remove(engine, "before_cursor_execute", listen)
    assert len(seen) == 1 and "forecast_latest" in seen[0]


def test_a_driver_error_is_raised_as_sqlalchemy_raises_it(engine) -> None:
    """The same exception class (and so the same API answer) as SQLAlchemy's execution of the statement."""
    from sqlalchemy import column, table
    from sqlalchemy.orm import Session

    stmt = select(table("no_such_table", column("x")).c.x)
    with Session(engine) as s, pytest.raises(DBAPIError) as core:
        s.execute(stmt)
    with Session(engine) as s, pytest.raises(DBAPIError) as driver:
        DriverStatement(stmt).rows(s.connection(), {})
    assert type(driver.value) is type(core.value) and type(driver.value.orig) is type(core.value.orig)
    assert "no_such_table" in str(driver.value)
    assert is_database_unavailable(driver.value) == is_database_unavailable(core.value)


def test_read_recent_matches_the_stored_rows(client, make_building, session) -> None:
    """The decision's one read (readings + champion + horizon forecasts) against plain ORM reads."""
    b = make_building()
    rows = readings_series(96, start=T0 + timedelta(minutes=15))
    del rows[50]
    _post(client, b, rows)
    at = T0 + timedelta(days=1)
    points = [
        {"timestamp": (at + timedelta(minutes=15 * k)).isoformat(), "outdoor_temp_c": 10.0 + k / 4, "solar_w_m2": 3.0 * k}
        for k in range(1, 110)
    ]
    r = client.post(b.url("/forecasts"), json={"issued_at": at.isoformat(), "points": points}, headers=b.headers)
    assert r.status_code == 200, r.text
    readings, forecast, champion, token_valid, control = decisions.read_recent(session, building_id=b.id, at=at)
    assert not token_valid and control is None  # no token to check, no settings read with it
    from service.domain.security import hash_token

    # With the token check comes the building's control settings (a cached building row may be stale).
    checked = decisions.read_recent(session, building_id=b.id, at=at, token_hash=hash_token(b.token))
    assert checked.control == buildings.control_of(buildings.get(session, building_id=b.id))

    assert decisions.read_recent(session, building_id=b.id, at=at, token_hash=hash_token(b.token)).token_valid
    assert not decisions.read_recent(session, building_id=b.id, at=at, token_hash=hash_token("mgw_other")).token_valid
    stored = session.scalars(
        select(Reading).where(Reading.building_id == b.id, Reading.ts > at - decisions.HISTORY_READ, Reading.ts <= at)
        .order_by(Reading.ts)
    ).all()
    assert readings.shape == (47, 8) and (readings[:, 0] == 0).all()  # the last 12 h, one missing
    assert readings[:, 1].tolist() == [r.ts.timestamp() for r in stored]
    assert readings[:, 2].tolist() == [r.zone_temp_c for r in stored]
    assert readings[:, 7].tolist() == [r.supply_airflow_m3s for r in stored]
    assert champion is None  # none yet
    assert forecast.shape == (decisions.FORECAST_STEPS_READ, 8) and (forecast[:, 0] == 1).all()
    assert forecast[:, 1].tolist() == [(at + timedelta(minutes=15 * k)).timestamp() for k in range(1, 97)]
    assert forecast[:, 3].tolist() == [10.0 + k / 4 for k in range(1, 97)]
    assert (forecast[:, [2, 5, 6, 7]] == 0).all()
    from tests.decisions.test_champion_cache import _add_version

    mv_id = _add_version(session, b.id, 4, "champion", None)
    assert decisions.read_recent(session, building_id=b.id, at=at).champion == (mv_id, 4) == decisions.champion_ref(session, b.id)


def test_typed_rows_are_the_core_executions(client, make_building, session) -> None:
    """``rows(typed=True)``: the values SQLAlchemy's execution gives (aware UTC datetimes on SQLite too,
    NULLs kept), as the ingestion reads and the data trigger use them."""
    from sqlalchemy import func

    b = make_building()
    _post(client, b, readings_series(5, start=T0 + timedelta(minutes=15)))
    stmt = select(
        select(func.min(Reading.ts)).where(Reading.building_id == bindparam("b")).scalar_subquery().label("first"),
        select(func.max(Reading.ts)).where(Reading.building_id == bindparam("none")).scalar_subquery().label("none"),
        literal("x").label("text"),
    )
    params = {"b": b.id, "none": "no-such-building"}
    assert DriverStatement(stmt).rows(session.connection(), params, typed=True) == [tuple(session.execute(stmt, params).one())]
    rows = select(Reading.ts, Reading.zone_temp_c).where(Reading.building_id == bindparam("b")).order_by(Reading.ts)
    got = DriverStatement(rows).rows(session.connection(), {"b": b.id}, typed=True)
    assert got == [tuple(r) for r in session.execute(rows, {"b": b.id})]
    assert got[0][0] == T0 + timedelta(minutes=15) and got[0][0].tzinfo is not None


def test_driver_execute_raises_sqlalchemys_errors(client, make_building, session) -> None:
    from sqlalchemy.exc import IntegrityError

    from service.storage import driver

    b = make_building()
    _post(client, b, readings_series(1))
    mark = "?" if session.get_bind().dialect.paramstyle == "qmark" else "%s"
    sql = f"INSERT INTO readings (building_id, ts) VALUES ({mark}, {mark})"
    ts = session.execute(select(Reading.ts)).scalar_one()
    with pytest.raises(IntegrityError):  # the primary key (and the NOT NULL values): what the ingestion retries on
        driver.execute(session.connection(), sql, (b.id, Reading.__table__.c.ts.type.process_bind_param(ts, session.get_bind().dialect)))
    session.rollback()


def test_sqlite_unixepoch_gives_what_strftime_gave() -> None:
    """epoch_seconds on SQLite 3.38+ is unixepoch(); over the accepted range of stored texts (1900 to
    8999, before 1970 too, with a fraction) it gives the integers strftime('%s') gave."""
    import sqlite3

    import pytest

    if sqlite3.sqlite_version_info < (3, 38, 0):
        pytest.skip("SQLite before 3.38 has no unixepoch(); epoch_seconds uses strftime there")
    rng = random.Random(3)
    t0 = datetime(1900, 1, 1, tzinfo=UTC)
    stamps = [t0 + timedelta(seconds=rng.randrange(int(7100 * 365.25 * 86400)), microseconds=rng.choice([0, 1, 500000]))
              for _ in range(2000)] + [datetime(1970, 1, 1, tzinfo=UTC), datetime(1969, 12, 31, 23, 59, 59, 500000, tzinfo=UTC)]
    texts = [ts.replace(tzinfo=None).isoformat(" ", "microseconds") for ts in stamps]  # UTCDateTime's text
    db = sqlite3.connect(":memory:")
    got = [db.execute("SELECT unixepoch(?), CAST(strftime('%s', ?) AS INTEGER)", (t, t)).fetchone() for t in texts]
    assert all(a == b for a, b in got)
    whole = [(ts, a) for ts, (a, _) in zip(stamps, got, strict=True) if ts.microsecond == 0]
    assert whole and all(a == (ts - datetime(1970, 1, 1, tzinfo=UTC)).total_seconds() for ts, a in whole)
