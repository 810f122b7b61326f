"""The migrations build the schema the models describe, on both backends, and go down and up again."""

from __future__ import annotations

from pathlib import Path

from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import inspect

from service.storage import migrate
from service.storage.base import Base
from service.storage.db import make_engine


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
        diff = compare_metadata(MigrationContext.configure(conn, opts={"compare_type": True}), Base.metadata)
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
    fks = {fk["name"] for fk in insp.get_foreign_keys("readings")}
    assert fks == {"fk_readings_building_id_buildings"}
    uniques = {uq["name"] for uq in insp.get_unique_constraints("buildings")}
    assert "uq_buildings_gateway_token_hash" in uniques
