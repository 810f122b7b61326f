"""The building references of readings and forecasts, on both backends: foreign keys on SQLite,
statement-level triggers on Postgres (migration 0007), with the same guarantees."""

from __future__ import annotations

import threading
import time
from datetime import UTC, datetime, timedelta

import pytest
from sqlalchemy import func, select, text, update
from sqlalchemy.engine import Engine
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from service.domain import buildings, forecasts, readings
from service.storage import bulk
from service.storage.models import Building, ForecastLatest, ForecastPoint, Reading

T0 = datetime(2024, 6, 1, tzinfo=UTC)
COLUMNS = ("building_id", "ts", "zone_temp_c", "outdoor_temp_c", "solar_w_m2", "occupancy", "hvac_power_w",
           "supply_airflow_m3s", "created_at", "updated_at")


class _Reading:
    def __init__(self, ts: datetime) -> None:
        self.timestamp, self.zone_temp_c, self.outdoor_temp_c, self.solar_w_m2 = ts, 24.0, 30.0, 500.0
        self.occupancy, self.hvac_power_w, self.supply_airflow_m3s = 1.0, -1000.0, 0.1


class _Point:
    def __init__(self, ts: datetime) -> None:
        self.timestamp, self.outdoor_temp_c, self.solar_w_m2 = ts, 30.0, 400.0


def _rows(building_id: str, n: int) -> list[tuple[object, ...]]:
    return [(building_id, T0 + timedelta(minutes=15 * i), 24.0, 30.0, 500.0, 1.0, -1000.0, 0.1, T0, T0)
            for i in range(n)]


def _count(session: Session, model: type, building_id: str) -> int:
    return session.scalar(select(func.count()).select_from(model).where(model.building_id == building_id))  # type: ignore[attr-defined]


def test_rows_of_an_unknown_building_are_refused(session: Session) -> None:
    b, _ = buildings.create(session, name="known", timezone="UTC")
    with pytest.raises(IntegrityError):
        bulk.insert_rows(session, Reading.__table__, COLUMNS, [*_rows(b.id, 3), *_rows("no-such-building", 1)[0:1]])
    session.rollback()
    assert _count(session, Reading, b.id) == 0  # the statement wrote nothing
    with pytest.raises(IntegrityError):
        readings.ingest(session, building_id="no-such-building", readings=[_Reading(T0)], now=T0)
    session.rollback()
    with pytest.raises(IntegrityError):
        forecasts.ingest(session, building_id="no-such-building", issued_at=T0, points=[_Point(T0 + timedelta(minutes=15))])
    session.rollback()
    # An UPDATE that points stored rows at a building that does not exist is refused too.
    readings.ingest(session, building_id=b.id, readings=[_Reading(T0)], now=T0)
    with pytest.raises(IntegrityError):
        session.execute(update(Reading).where(Reading.building_id == b.id).values(building_id="no-such-building"))
    session.rollback()
    assert _count(session, Reading, b.id) == 1


def test_deleting_a_building_deletes_its_readings_and_forecasts(session: Session) -> None:
    keep, _ = buildings.create(session, name="kept", timezone="UTC")
    gone, _ = buildings.create(session, name="deleted", timezone="UTC")
    for b in (keep, gone):
        readings.ingest(session, building_id=b.id, readings=[_Reading(T0 + timedelta(minutes=15 * i)) for i in range(5)],
                        now=T0)
        forecasts.ingest(session, building_id=b.id, issued_at=T0,
                         points=[_Point(T0 + timedelta(minutes=15 * i)) for i in range(1, 4)])
    session.execute(Building.__table__.delete().where(Building.id == gone.id))
    session.commit()
    for model in (Reading, ForecastPoint, ForecastLatest):
        assert _count(session, model, gone.id) == 0
        assert _count(session, model, keep.id) > 0


def test_a_referenced_building_id_cannot_change(session: Session) -> None:
    b, _ = buildings.create(session, name="b", timezone="UTC")
    readings.ingest(session, building_id=b.id, readings=[_Reading(T0)], now=T0)
    with pytest.raises(IntegrityError):
        session.execute(update(Building).where(Building.id == b.id).values(id="another-id"))
        session.flush()
    session.rollback()
    # Other changes of the row are fine (the trigger on Postgres looks at the key only).
    session.execute(update(Building).where(Building.id == b.id).values(name="renamed"))
    session.commit()
    assert session.get(Building, b.id).name == "renamed"  # type: ignore[union-attr]


def test_a_delete_waits_for_a_write_in_progress_and_then_removes_its_rows(engine: Engine, backend: str) -> None:
    """The guarantee of the per-row foreign key's lock: a building deleted while one of its batches is
    being written waits for the write, then deletes its rows; no reading outlives its building."""
    if backend != "postgres":
        pytest.skip("SQLite serialises writers: a delete cannot overlap a write")
    with Session(engine) as s:
        b, _ = buildings.create(s, name="b", timezone="UTC")
        bid = b.id
    writer = engine.connect()
    tx = writer.begin()
    bulk.insert_rows(writer, Reading.__table__, COLUMNS, _rows(bid, 50))  # not committed yet
    done = threading.Event()

    def delete() -> None:
        with engine.begin() as conn:
            conn.execute(text("SET LOCAL lock_timeout = '20s'"))
            conn.execute(Building.__table__.delete().where(Building.id == bid))
        done.set()

    t = threading.Thread(target=delete)
    t.start()
    time.sleep(0.5)
    assert not done.is_set()  # the DELETE waits on the write's lock of the building
    tx.commit()
    writer.close()
    t.join(30)
    assert done.is_set()
    with Session(engine) as s:
        assert _count(s, Reading, bid) == 0 and s.get(Building, bid) is None


def test_0007_keeps_the_rows_and_goes_down_to_the_foreign_keys(fresh_db_url: str) -> None:
    from sqlalchemy import inspect

    from service.storage import migrate
    from service.storage.db import make_engine

    migrate.upgrade(fresh_db_url, "0006")
    engine = make_engine(fresh_db_url)
    try:
        with Session(engine) as s:
            s.execute(text(
                "INSERT INTO buildings (id, name, timezone, comfort_occupied_lower_c, comfort_occupied_upper_c, "
                "comfort_unoccupied_lower_c, comfort_unoccupied_upper_c, hvac_supply_air_temp_c, hvac_airflow_min_m3s, "
                "hvac_airflow_max_m3s, peak_start, peak_end, gateway_token_hash, created_at) VALUES ('b', 'b', 'UTC', "
                "18, 24, 18, 32, 13, 0, 0.16, '15:00:00', '18:00:00', 'h', '2024-01-01 00:00:00+00:00')"))
            bulk.insert_rows(s, Reading.__table__, COLUMNS, _rows("b", 4))
            s.commit()
        migrate.upgrade(fresh_db_url)
        with Session(engine) as s:
            assert _count(s, Reading, "b") == 4
            with pytest.raises(IntegrityError):
                bulk.insert_rows(s, Reading.__table__, COLUMNS, _rows("nobody", 1))
            s.rollback()
        migrate.downgrade(fresh_db_url, "0006")
        names = {t: {fk["name"] for fk in inspect(engine).get_foreign_keys(t)}
                 for t in ("readings", "forecast_points", "forecast_latest")}
        assert names == {t: {f"fk_{t}_building_id_buildings"} for t in names}
        with Session(engine) as s:
            assert _count(s, Reading, "b") == 4
            with pytest.raises(IntegrityError):
                bulk.insert_rows(s, Reading.__table__, COLUMNS, _rows("nobody", 1))
    finally:
        engine.dispose()
