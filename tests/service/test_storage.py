"""Storage layer on both backends: aware UTC times round-trip, naive ones are refused, order is by instant."""

from __future__ import annotations

import time
import uuid
from datetime import UTC, datetime, timedelta, timezone

import pytest
from sqlalchemy import select
from sqlalchemy.exc import StatementError
from sqlalchemy.orm import Session

from service.domain import buildings
from service.storage.models import Building, Reading

VALUES = dict(
    zone_temp_c=24.0,
    outdoor_temp_c=30.0,
    solar_w_m2=100.0,
    occupancy=0.5,
    hvac_power_w=-1000.0,
    supply_airflow_m3s=0.1,
)


def test_aware_times_come_back_aware_utc(session: Session) -> None:
    building, _ = buildings.create(session, name="b", timezone="America/Denver")
    denver = timezone(timedelta(hours=-7))
    ts = datetime(2024, 6, 1, 15, 0, tzinfo=denver)
    session.add(Reading(building_id=building.id, ts=ts, **VALUES))
    session.commit()
    session.expunge_all()
    stored = session.scalars(select(Reading)).one()
    assert stored.ts == ts
    assert stored.ts.tzinfo is UTC and stored.ts.hour == 22
    created = session.get(Building, building.id)
    assert created is not None and created.created_at.tzinfo is UTC


def test_naive_datetime_is_refused(session: Session) -> None:
    building, _ = buildings.create(session, name="b", timezone="UTC")
    session.add(Reading(building_id=building.id, ts=datetime(2024, 6, 1, 15, 0), **VALUES))
    with pytest.raises(StatementError, match="naive datetime"):
        session.commit()


def test_order_and_comparison_are_by_instant_across_offsets(session: Session) -> None:
    building, _ = buildings.create(session, name="b", timezone="UTC")
    plus2 = timezone(timedelta(hours=2))
    # 10:00+02:00 (08:00Z) is before 09:00Z even though "10" > "09".
    times = [datetime(2024, 6, 1, 9, 0, tzinfo=UTC), datetime(2024, 6, 1, 10, 0, tzinfo=plus2)]
    for ts in times:
        session.add(Reading(building_id=building.id, ts=ts, **VALUES))
    session.commit()
    got = session.scalars(select(Reading.ts).order_by(Reading.ts)).all()
    assert [t.hour for t in got] == [8, 9]
    later = session.scalars(
        select(Reading.ts).where(Reading.ts > datetime(2024, 6, 1, 10, 30, tzinfo=plus2))
    ).all()
    assert [t.hour for t in later] == [9]


def test_deleting_a_building_cascades(session: Session) -> None:
    building, _ = buildings.create(session, name="b", timezone="UTC")
    session.add(Reading(building_id=building.id, ts=datetime(2024, 6, 1, tzinfo=UTC), **VALUES))
    session.commit()
    session.delete(building)
    session.commit()
    assert session.scalars(select(Reading)).all() == []


def test_sqlite_text_format_is_sqlalchemys() -> None:
    # UTCDateTime writes SQLite text itself (fast path); it must equal what SQLAlchemy's
    # DATETIME would write, or range queries and equality would compare different strings.
    from sqlalchemy import DateTime
    from sqlalchemy.dialects import sqlite

    from service.storage.base import UTCDateTime

    dialect = sqlite.dialect()
    ours = UTCDateTime().bind_processor(dialect)
    theirs = DateTime().dialect_impl(dialect).bind_processor(dialect)
    back = UTCDateTime().result_processor(dialect, None)
    for ts in [
        datetime(2024, 6, 1, tzinfo=UTC),
        datetime(1999, 12, 31, 23, 45, 0, 123456, tzinfo=UTC),
        datetime(2024, 6, 1, 15, 0, tzinfo=timezone(timedelta(hours=-7))),
    ]:
        assert ours(ts) == theirs(ts.astimezone(UTC).replace(tzinfo=None))
        assert back(ours(ts)) == ts and back(ours(ts)).tzinfo is UTC
    with pytest.raises(ValueError, match="naive"):
        ours(datetime(2024, 6, 1))


def test_a_postgres_checkout_pings_only_a_connection_the_server_closed(engine, backend, monkeypatch) -> None:
    """No round trip per checkout (SQLAlchemy's pool_pre_ping): the checkout pings only when the
    connection's socket has something unread, and replaces a connection the server terminated."""
    if backend != "postgres":
        pytest.skip("Postgres pool checkout")
    import psycopg
    from sqlalchemy import make_url, text

    from service.storage.db import make_engine

    name = f"modnn-ping-{uuid.uuid4().hex[:8]}"
    url = make_url(engine.url).update_query_dict({"application_name": name}).render_as_string(hide_password=False)
    own = make_engine(url)
    pings: list[int] = []
    real_ping = own.dialect.do_ping
    monkeypatch.setattr(own.dialect, "do_ping", lambda c: pings.append(1) or real_ping(c))
    try:
        for _ in range(3):
            with own.connect() as c:
                assert c.execute(text("SELECT 1")).scalar() == 1
        assert pings == []  # a live idle connection: no ping
        u = make_url(engine.url)
        with psycopg.connect(host=u.host or "127.0.0.1", port=u.port or 5432, user=u.username, dbname=u.database,
                             autocommit=True) as admin:
            killed = admin.execute("SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE application_name = %s",
                                   (name,)).fetchall()
        assert killed
        time.sleep(0.2)  # the server's FATAL message and EOF reach the pooled connection's socket
        with own.connect() as c:
            assert c.execute(text("SELECT 1")).scalar() == 1  # a new connection, no error
        assert pings == [1]
    finally:
        own.dispose()
