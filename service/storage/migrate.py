"""Run the Alembic migrations from the ``migrations`` package (found with importlib, no alembic.ini)."""

from __future__ import annotations

import importlib.resources
import logging
from collections.abc import Callable

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Connection, Engine, ForeignKeyConstraint

logger = logging.getLogger(__name__)

# On Postgres the building references of these tables are statement-level triggers, not foreign keys
# (migration 0007); the models declare the foreign keys SQLite keeps.
TRIGGER_REFERENCES = frozenset({"readings", "forecast_points", "forecast_latest"})


def include_object_for(dialect_name: str) -> Callable[..., bool]:
    """Alembic's ``include_object`` hook for comparing the models with a database of this dialect: on
    Postgres it leaves out the foreign keys of :data:`TRIGGER_REFERENCES` to buildings (triggers there)."""

    def include_object(obj: object, name: str | None, type_: str, reflected: bool, compare_to: object) -> bool:
        if dialect_name != "postgresql" or type_ != "foreign_key_constraint":
            return True
        fk = obj if isinstance(obj, ForeignKeyConstraint) else compare_to
        if not isinstance(fk, ForeignKeyConstraint) or fk.table is None:
            return True
        return not (fk.table.name in TRIGGER_REFERENCES and fk.referred_table.name == "buildings")

    return include_object


def script_location() -> str:
    """Return the directory of the ``migrations`` package, installed or in a checkout."""
    return str(importlib.resources.files("migrations"))


def alembic_config(database_url: str | None = None, *, connection: Connection | None = None) -> Config:
    """Build an Alembic config for a URL, or for an open connection (which is then used as is)."""
    cfg = Config()
    cfg.set_main_option("script_location", script_location())
    if database_url is not None:
        # ConfigParser interpolation: a literal % in a password must be doubled.
        cfg.set_main_option("sqlalchemy.url", database_url.replace("%", "%%"))
    if connection is not None:
        cfg.attributes["connection"] = connection
    return cfg


def upgrade(database_url: str, revision: str = "head") -> None:
    """Upgrade the database at ``database_url`` to ``revision`` (default: head)."""
    command.upgrade(alembic_config(database_url), revision)


def downgrade(database_url: str, revision: str) -> None:
    """Downgrade the database at ``database_url`` to ``revision`` ("base" empties it)."""
    command.downgrade(alembic_config(database_url), revision)


def head_revision() -> str:
    """Return the head revision of the migration scripts."""
    head = ScriptDirectory.from_config(alembic_config()).get_current_head()
    assert head is not None, "the migrations package has no revision"
    return head


def current_revision(connection: Connection) -> str | None:
    """Return the revision the connected database is at (None before the first migration)."""
    return MigrationContext.configure(connection).get_current_revision()


def is_at_head(engine: Engine) -> bool:
    """Tell whether the database answers and is migrated to head (raises if it does not answer)."""
    with engine.connect() as connection:
        return current_revision(connection) == head_revision()
