"""Driver-level bulk writes on both backends: values come back exactly as the ORM would have stored them."""

from __future__ import annotations

from datetime import UTC, datetime, time, timedelta, timezone

from sqlalchemy import select
from sqlalchemy.orm import Session

from service.storage import bulk
from service.storage.models import Building, Reading


def _building_row(id_: str, name: str, created_at: datetime) -> tuple[object, ...]:
    return (
        id_,
        name,
        "UTC",
        18.0,
        24.0,
        18.0,
        32.0,
        13.0,
        0.0,
        0.16,
        time(15),
        time(18),
        "h" + id_,
        created_at,
    )


COLUMNS = (
    "id",
    "name",
    "timezone",
    "comfort_occupied_lower_c",
    "comfort_occupied_upper_c",
    "comfort_unoccupied_lower_c",
    "comfort_unoccupied_upper_c",
    "hvac_supply_air_temp_c",
    "hvac_airflow_min_m3s",
    "hvac_airflow_max_m3s",
    "peak_start",
    "peak_end",
    "gateway_token_hash",
    "created_at",
)


def test_insert_and_update_round_trip_awkward_values(session: Session) -> None:
    table = Building.__table__
    names = ["plain", 'with "quotes", commas {braces}', "back\\slash", "unicodé ☀", "NULL", ""]
    created = datetime(2024, 6, 1, 12, 0, 0, 123456, tzinfo=timezone(timedelta(hours=-7)))
    bulk.insert_rows(
        session, table, COLUMNS, [_building_row(str(i), n, created) for i, n in enumerate(names)]
    )
    session.commit()
    got = session.execute(
        select(Building.name, Building.created_at, Building.peak_start).order_by(Building.id)
    ).all()
    assert [g[0] for g in got] == names
    assert {g[1] for g in got} == {created} and got[0][1].tzinfo is UTC
    assert got[0][2] == time(15)

    bulk.update_rows(session, table, ("id",), ("name",), [("1", 'renamed "x"'), ("4", "{also}")])
    bulk.update_rows(session, table, ("id",), (), [("5",)], value_constants={"timezone": "Europe/Paris"})
    bulk.update_rows(session, table, (), ("name",), [("by constant key",)], key_constants={"id": "2"})
    session.commit()
    session.expire_all()
    assert session.get(Building, "1").name == 'renamed "x"'  # type: ignore[union-attr]
    assert session.get(Building, "4").name == "{also}"  # type: ignore[union-attr]
    assert session.get(Building, "0").name == "plain"  # type: ignore[union-attr]
    assert session.get(Building, "5").timezone == "Europe/Paris"  # type: ignore[union-attr]
    assert session.get(Building, "2").name == "by constant key"  # type: ignore[union-attr]


def test_floats_round_trip_exactly(session: Session) -> None:
    bulk.insert_rows(
        session, Building.__table__, COLUMNS, [_building_row("b", "b", datetime(2024, 1, 1, tzinfo=UTC))]
    )
    values = [0.1, 1 / 3, -1234.5678901234567, 1e-300, 5e-324, 99999.99999999999, 0.0, -0.0]
    t0 = datetime(2024, 6, 1, tzinfo=UTC)
    cols = (
        "building_id",
        "ts",
        "zone_temp_c",
        "outdoor_temp_c",
        "solar_w_m2",
        "occupancy",
        "hvac_power_w",
        "supply_airflow_m3s",
        "created_at",
        "updated_at",
    )
    rows = [("b", t0 + timedelta(minutes=15 * i), v, v, v, v, v, v, t0, t0) for i, v in enumerate(values)]
    bulk.insert_rows(session, Reading.__table__, cols, rows)
    session.commit()
    got = session.scalars(select(Reading.hvac_power_w).order_by(Reading.ts)).all()
    assert got == values


def test_datetimes_round_trip_exactly(session: Session) -> None:
    """Any offset, microseconds, before the Postgres epoch (2000) and far after it: the same instant back."""
    bulk.insert_rows(
        session, Building.__table__, COLUMNS, [_building_row("b", "b", datetime(2024, 1, 1, tzinfo=UTC))]
    )
    stamps = [
        datetime(1999, 12, 31, 23, 59, 59, 999999, tzinfo=UTC),
        datetime(1900, 1, 1, tzinfo=UTC),
        datetime(2000, 1, 1, tzinfo=UTC),
        datetime(2024, 6, 1, 12, 0, 0, 1, tzinfo=timezone(timedelta(hours=-7))),
        datetime(2024, 6, 1, 12, 0, 0, tzinfo=timezone(timedelta(hours=5, minutes=45))),
        datetime(8999, 12, 31, 23, 45, tzinfo=UTC),
    ]
    cols = ("building_id", "ts", "zone_temp_c", "outdoor_temp_c", "solar_w_m2", "occupancy", "hvac_power_w",
            "supply_airflow_m3s", "created_at", "updated_at")
    rows = [("b", ts, 1.0, 2.0, 3.0, 0.5, -4.0, 0.1, ts, ts) for ts in stamps]
    bulk.insert_rows(session, Reading.__table__, cols, rows)
    session.commit()
    got = session.execute(select(Reading.ts, Reading.created_at).order_by(Reading.ts)).all()
    assert [g[0] for g in got] == sorted(stamps) and [g[1] for g in got] == sorted(stamps)
    assert all(g[0].tzinfo is UTC for g in got)
    # An update with datetime and float arrays (the key a datetime column).
    bulk.update_rows(session, Reading.__table__, ("ts",), ("zone_temp_c", "updated_at"),
                     [(stamps[3], 0.1 + 0.2, stamps[0])], key_constants={"building_id": "b"})
    session.commit()
    session.expire_all()
    assert session.execute(select(Reading.zone_temp_c, Reading.updated_at).where(Reading.ts == stamps[3])).one() == (
        0.1 + 0.2, stamps[0])


def test_naive_datetimes_are_refused(session: Session) -> None:
    import pytest

    with pytest.raises(ValueError, match="naive datetime"):
        bulk.insert_rows(session, Building.__table__, COLUMNS,
                         [_building_row("n", "n", datetime(2024, 1, 1))])  # noqa: DTZ001


def test_postgres_takes_binary_arrays(session: Session, backend: str) -> None:
    """On Postgres (psycopg) float and datetime columns go as binary arrays, strings as text literals."""
    conn = session.connection()
    params = bulk._pg_literals([(1.5, datetime(2024, 1, 1, tzinfo=UTC), "a")] * 2, 3, bulk._binary(conn))
    if backend == "postgres":
        assert isinstance(params[0], bulk.PgBinaryArray) and isinstance(params[1], bulk.PgBinaryArray)
        got = conn.exec_driver_sql("SELECT %s::float8[], %s::timestamptz[]", (params[0], params[1])).one()
        assert got == ([1.5, 1.5], [datetime(2024, 1, 1, tzinfo=UTC)] * 2)
    else:
        assert not bulk._binary(conn) and isinstance(params[0], str)
    assert params[2] == '{"a","a"}'
