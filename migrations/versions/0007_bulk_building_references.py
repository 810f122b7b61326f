"""Postgres: the building reference of readings and forecasts checked per statement, not per row.

A FOREIGN KEY is checked by a trigger on every row: for a 1000-row readings batch that is 1000
lookups and locks of the one building, about half the INSERT's time (9.8 against 4.8 ms on the
development machine). On Postgres this revision replaces the foreign keys of ``readings``,
``forecast_points`` and ``forecast_latest`` to ``buildings`` with statement-level triggers that
keep what the foreign key guaranteed:

- an INSERT or UPDATE of rows whose building does not exist fails with ``foreign_key_violation``
  (SQLSTATE 23503, an IntegrityError to SQLAlchemy, as before);
- the buildings the statement's rows reference are locked ``FOR KEY SHARE`` until the transaction
  ends, as the per-row check locked them, so a concurrent DELETE of the building waits for the
  write (and then removes its rows) instead of leaving them orphaned;
- deleting a building deletes its rows in these tables (the foreign keys' ON DELETE CASCADE);
- changing a building's id while rows reference it fails (the foreign keys' NO ACTION).

SQLite keeps its foreign keys (checked in process, a fraction of a millisecond per batch), and
the models still declare them; ``migrations/env.py`` leaves these three out of the comparison of
models and schema on Postgres. The downgrade puts the foreign keys back (validating every row).

Revision ID: 0007
Revises: 0006
Create Date: statement-level building references on Postgres
"""

from __future__ import annotations

from collections.abc import Sequence

from alembic import op

revision: str = "0007"
down_revision: str | Sequence[str] | None = "0006"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

# The tables whose foreign key to buildings.id (column building_id, ON DELETE CASCADE) becomes triggers.
TABLES = ("readings", "forecast_points", "forecast_latest")

_CHECK = """
CREATE FUNCTION modnn_check_building_reference() RETURNS trigger LANGUAGE plpgsql AS $$
DECLARE
    missing text;
BEGIN
    -- What the per-row foreign key check did, once per statement: lock the referenced buildings
    -- against a concurrent DELETE or key change, and refuse a row whose building does not exist.
    PERFORM 1 FROM buildings b WHERE b.id IN (SELECT DISTINCT n.building_id FROM new_rows n) FOR KEY SHARE OF b;
    SELECT n.building_id INTO missing FROM new_rows n
        WHERE NOT EXISTS (SELECT 1 FROM buildings b WHERE b.id = n.building_id) LIMIT 1;
    IF FOUND THEN
        RAISE foreign_key_violation USING
            MESSAGE = format('insert or update on table "%s" violates the building reference', TG_TABLE_NAME),
            DETAIL = format('Key (building_id)=(%s) is not present in table "buildings".', missing),
            TABLE = TG_TABLE_NAME, CONSTRAINT = 'fk_' || TG_TABLE_NAME || '_building_id_buildings';
    END IF;
    RETURN NULL;
END $$
"""

_CASCADE = """
CREATE FUNCTION modnn_delete_building_rows() RETURNS trigger LANGUAGE plpgsql AS $$
BEGIN
    DELETE FROM readings t USING old_rows o WHERE t.building_id = o.id;
    DELETE FROM forecast_points t USING old_rows o WHERE t.building_id = o.id;
    DELETE FROM forecast_latest t USING old_rows o WHERE t.building_id = o.id;
    RETURN NULL;
END $$
"""

_KEY_CHANGE = """
CREATE FUNCTION modnn_refuse_referenced_key_change() RETURNS trigger LANGUAGE plpgsql AS $$
DECLARE
    moved text;
BEGIN
    SELECT o.id INTO moved FROM old_rows o
        WHERE NOT EXISTS (SELECT 1 FROM new_rows n WHERE n.id = o.id)
          AND (EXISTS (SELECT 1 FROM readings t WHERE t.building_id = o.id)
               OR EXISTS (SELECT 1 FROM forecast_points t WHERE t.building_id = o.id)
               OR EXISTS (SELECT 1 FROM forecast_latest t WHERE t.building_id = o.id))
        LIMIT 1;
    IF FOUND THEN
        RAISE foreign_key_violation USING
            MESSAGE = 'update on table "buildings" violates a building reference',
            DETAIL = format('Key (id)=(%s) is still referenced by readings or forecasts.', moved);
    END IF;
    RETURN NULL;
END $$
"""


def _postgres() -> bool:
    return op.get_bind().dialect.name == "postgresql"


def upgrade() -> None:
    if not _postgres():
        return
    op.execute(_CHECK)
    op.execute(_CASCADE)
    op.execute(_KEY_CHANGE)
    for table in TABLES:
        op.drop_constraint(f"fk_{table}_building_id_buildings", table, type_="foreignkey")
        for event in ("INSERT", "UPDATE"):
            op.execute(
                f"CREATE TRIGGER {table}_building_{event.lower()} AFTER {event} ON {table} "
                "REFERENCING NEW TABLE AS new_rows FOR EACH STATEMENT EXECUTE FUNCTION modnn_check_building_reference()"
            )
    op.execute(
        "CREATE TRIGGER buildings_delete_rows AFTER DELETE ON buildings REFERENCING OLD TABLE AS old_rows "
        "FOR EACH STATEMENT EXECUTE FUNCTION modnn_delete_building_rows()"
    )
    op.execute(
        "CREATE TRIGGER buildings_key_change AFTER UPDATE ON buildings REFERENCING OLD TABLE AS old_rows "
        "NEW TABLE AS new_rows FOR EACH STATEMENT EXECUTE FUNCTION modnn_refuse_referenced_key_change()"
    )


def downgrade() -> None:
    if not _postgres():
        return
    op.execute("DROP TRIGGER buildings_key_change ON buildings")
    op.execute("DROP TRIGGER buildings_delete_rows ON buildings")
    for table in TABLES:
        for event in ("insert", "update"):
            op.execute(f"DROP TRIGGER {table}_building_{event} ON {table}")
        op.create_foreign_key(f"fk_{table}_building_id_buildings", table, "buildings", ["building_id"], ["id"],
                              ondelete="CASCADE")
    op.execute("DROP FUNCTION modnn_refuse_referenced_key_change()")
    op.execute("DROP FUNCTION modnn_delete_building_rows()")
    op.execute("DROP FUNCTION modnn_check_building_reference()")
