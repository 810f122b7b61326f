"""Storage layer on both backends: aware UTC times round-trip, naive ones are refused, order is by instant."""

from __future__ import annotations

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
