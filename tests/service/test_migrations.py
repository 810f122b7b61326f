"""The migrations build the schema the models describe, on both backends, and go down and up again."""

from __future__ import annotations

import uuid
from datetime import UTC, datetime, time, timedelta
from pathlib import Path

from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import func, insert, inspect, select
from sqlalchemy.orm import Session

from service.domain import buildings, forecasts, registry
from service.domain.security import hash_token
from service.storage import migrate
from service.storage.base import Base
from service.storage.db import make_engine, make_sessionmaker
from service.storage.models import Building, ForecastLatest, ForecastPoint, ModelAuditEntry, Reading


def test_migrations_package_is_found_by_importlib() -> None:
    location = Path(migrate.script_location())
    assert (location / "env.py").is_file() and (location / "script.py.mako").is_file()
    # one linear chain: the head is the newest numbered file in versions/
    newest = max(p.name.split("_")[0] for p in (location / "versions").glob("[0-9]*_*.py"))
    assert migrate.head_revision() == newest


def test_upgrade_downgrade_upgrade_on_a_fresh_database(fresh_db_url: str) -> None:
    engine = make_engine(fresh_db_url)
    try:
        assert not migrate.is_at_head(engine)
        migrate.upgrade(fresh_db_url)
        assert migrate.is_at_head(engine)
        assert {"buildings", "readings", "forecast_points"} <= set(inspect(engine).get_table_names())
        migrate.downgrade(fresh_db_url, "base")
        assert set(inspect(engine).get_table_names()) <= {"alembic_version"}
        migrate.upgrade(fresh_db_url)
        assert migrate.is_at_head(engine)
    finally:
        engine.dispose()


def test_models_match_the_migrated_schema(engine) -> None:  # type: ignore[no-untyped-def]
    with engine.connect() as conn:
        opts = {"compare_type": True, "include_object": migrate.include_object_for(conn.dialect.name)}
        diff = compare_metadata(MigrationContext.configure(conn, opts=opts), Base.metadata)
    assert diff == [], f"models and migrations disagree; write a migration: {diff}"


def test_constraint_names_follow_the_naming_convention(engine) -> None:  # type: ignore[no-untyped-def]
    insp = inspect(engine)
    assert insp.get_pk_constraint("readings")["name"] == "pk_readings"
    assert insp.get_pk_constraint("readings")["constrained_columns"] == ["building_id", "ts"]
    assert insp.get_pk_constraint("forecast_points")["constrained_columns"] == [
        "building_id",
        "ts",
        "issued_at",
    ]
    postgres = engine.dialect.name == "postgresql"
    fks = {fk["name"] for fk in insp.get_foreign_keys("readings")}
    assert fks == (set() if postgres else {"fk_readings_building_id_buildings"})  # triggers on Postgres (0007)
    assert insp.get_pk_constraint("forecast_latest")["name"] == "pk_forecast_latest"
    assert insp.get_pk_constraint("forecast_latest")["constrained_columns"] == ["building_id", "ts"]
    if not postgres:
        (fk,) = insp.get_foreign_keys("forecast_latest")
        assert fk["name"] == "fk_forecast_latest_building_id_buildings" and fk["options"].get("ondelete") == "CASCADE"
    uniques = {uq["name"] for uq in insp.get_unique_constraints("buildings")}
    assert "uq_buildings_gateway_token_hash" in uniques


def _old_buildings(session: Session, names: list[str], created_at: datetime) -> list[str]:
    """Insert buildings as a revision before 0006 stores them (the model's Building has newer columns); return their ids."""
    rows = [
        {"id": str(uuid.uuid4()), "name": n, "timezone": "UTC", "comfort_occupied_lower_c": 18.0,
         "comfort_occupied_upper_c": 24.0, "comfort_unoccupied_lower_c": 18.0, "comfort_unoccupied_upper_c": 32.0,
         "hvac_supply_air_temp_c": 13.0, "hvac_airflow_min_m3s": 0.0, "hvac_airflow_max_m3s": 0.16,
         "peak_start": time(15), "peak_end": time(18),
         "gateway_token_hash": hash_token(f"token of {n}"), "created_at": created_at}
        for n in names
    ]
    session.execute(insert(Building.__table__), rows)
    return [r["id"] for r in rows]


def _winners(session, building_id: str, start: datetime, end: datetime) -> list[tuple]:  # type: ignore[no-untyped-def]
    return [(p.ts, p.issued_at, p.outdoor_temp_c, p.solar_w_m2)
            for p in forecasts.get_forecast(session, building_id=building_id, start=start, end=end)]


def _latest(session, building_id: str) -> list[tuple]:  # type: ignore[no-untyped-def]
    t = ForecastLatest
    stmt = (select(t.ts, t.issued_at, t.outdoor_temp_c, t.solar_w_m2)
            .where(t.building_id == building_id).order_by(t.ts))
    return [tuple(r) for r in session.execute(stmt)]


def test_0004_backfills_forecast_latest_with_the_winners_and_goes_down_again(fresh_db_url: str) -> None:
    """Forecast points stored before 0004 (several overlapping issues, out of order, two buildings): after the
    upgrade forecast_latest holds exactly get_forecast's winners; the downgrade drops only the table, and the
    upgrade after it backfills again."""
    t0 = datetime(2024, 6, 1, tzinfo=UTC)
    step = timedelta(minutes=15)
    migrate.upgrade(fresh_db_url, "0003")
    engine = make_engine(fresh_db_url)
    try:
        with make_sessionmaker(engine)() as session:
            ids = _old_buildings(session, ["a", "b"], t0)
            rows = []
            for b, building_id in enumerate(ids):
                # issues at hours 3, 0, 2, 1 (posted out of order), each 8 h from its hour, values per issue
                for h in (3, 0, 2, 1):
                    issued = t0 + timedelta(hours=h)
                    rows += [{"building_id": building_id, "ts": issued + step * (k + 1), "issued_at": issued,
                              "outdoor_temp_c": 10.0 * b + h + k / 100, "solar_w_m2": float(h * 100 + k),
                              "created_at": t0} for k in range(32)]
            session.execute(insert(ForecastPoint.__table__), rows)
            session.commit()
        assert "forecast_latest" not in inspect(engine).get_table_names()

        migrate.upgrade(fresh_db_url)
        assert migrate.is_at_head(engine)
        end = t0 + timedelta(hours=12)
        with make_sessionmaker(engine)() as session:
            for building_id in ids:
                expected = _winners(session, building_id, t0, end)
                assert len(expected) == 44  # 00:15 .. 11:00
                assert _latest(session, building_id) == expected
                # 01:15 is issue 1's (the latest covering it), 03:15 onwards issue 3's
                assert expected[4][1] == t0 + timedelta(hours=1) and expected[12][1] == t0 + timedelta(hours=3)
                got = forecasts.winning_weather(session, building_id=building_id, start=t0, end=end)
                assert [tuple(r) for r in got] == [(w[0], w[2], w[3]) for w in expected]

        migrate.downgrade(fresh_db_url, "0003")
        tables = set(inspect(engine).get_table_names())
        assert "forecast_latest" not in tables and "forecast_points" in tables
        with make_sessionmaker(engine)() as session:
            assert session.query(ForecastPoint).count() == 2 * 4 * 32  # the points are untouched
        migrate.upgrade(fresh_db_url)
        with make_sessionmaker(engine)() as session:
            for building_id in ids:
                assert _latest(session, building_id) == _winners(session, building_id, t0, end)
    finally:
        engine.dispose()


CONTROL_COLUMNS = {"control_mode", "control_comfort_weight", "control_peak_price", "control_demand_weight",
                   "control_comfort_margin_c"}


def test_0006_gives_existing_buildings_the_default_control_settings_and_goes_down_without_losing_data(
    fresh_db_url: str,
) -> None:
    """Buildings stored before 0006 get the default settings (server defaults); the old audit entries have no
    details. The downgrade drops the columns only: the buildings, their readings (which a copy of the
    buildings table would cascade away on SQLite) and the audit log stay; the upgrade after it defaults again."""
    t0 = datetime(2024, 6, 1, tzinfo=UTC)
    migrate.upgrade(fresh_db_url, "0005")
    engine = make_engine(fresh_db_url)

    def count(table: object) -> int:
        with engine.connect() as conn:
            return int(conn.execute(select(func.count()).select_from(table)).scalar_one())  # type: ignore[arg-type]

    try:
        with make_sessionmaker(engine)() as session:
            ids = _old_buildings(session, ["a", "b"], t0)
            session.execute(insert(Reading.__table__), [
                {"building_id": i, "ts": t0 + timedelta(minutes=15 * k), "zone_temp_c": 23.0, "outdoor_temp_c": 30.0,
                 "solar_w_m2": 500.0, "occupancy": 1.0, "hvac_power_w": -1000.0, "supply_airflow_m3s": 0.05,
                 "created_at": t0, "updated_at": t0} for i in ids for k in range(8)])
            session.execute(insert(ModelAuditEntry.__table__), [
                {"building_id": ids[0], "at": t0, "actor": "admin", "action": "rollback", "from_version": 2,
                 "to_version": 1, "reason": "before 0006"}])
            session.commit()
        assert not CONTROL_COLUMNS & {c["name"] for c in inspect(engine).get_columns("buildings")}

        migrate.upgrade(fresh_db_url)
        with make_sessionmaker(engine)() as session:
            for building_id in ids:
                # the settings they were served with before: the control law (mode "policy"), default weights
                assert buildings.control_of(buildings.get(session, building_id=building_id)) == buildings.ControlSettings(
                    mode="policy")
            (old,) = registry.get_audit(session, building_id=ids[0])
            assert (old.action, old.reason, old.details) == ("rollback", "before 0006", None)
            buildings.update_control(
                session, building_id=ids[0], changes={"mode": "mpc", "comfort_weight": 90}, actor="admin", reason="r"
            )

        migrate.downgrade(fresh_db_url, "0005")
        insp = inspect(engine)
        assert not CONTROL_COLUMNS & {c["name"] for c in insp.get_columns("buildings")}
        assert "details" not in {c["name"] for c in insp.get_columns("model_audit_log")}
        assert (count(Building.__table__), count(Reading.__table__), count(ModelAuditEntry.__table__)) == (2, 16, 2)

        migrate.upgrade(fresh_db_url)
        with make_sessionmaker(engine)() as session:
            changed = buildings.get(session, building_id=ids[0])
            # the settings went with the columns: back to the defaults of the rows that predate 0006
            assert buildings.control_of(changed) == buildings.ControlSettings(mode="policy")
    finally:
        engine.dispose()
