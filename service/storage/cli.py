"""``modnn migrate``: apply the Alembic migrations and exit."""

from __future__ import annotations

import argparse

from service.config import Settings
from service.storage import migrate
from service.storage.db import make_engine


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--database-url", help="SQLAlchemy URL (default: MODNN_DATABASE_URL or the SQLite file)"
    )
    parser.add_argument("--revision", default="head", help="target revision (default: head)")


def run(args: argparse.Namespace) -> int:
    overrides = {"database_url": args.database_url} if args.database_url else {}
    settings = Settings(**overrides)
    migrate.upgrade(settings.database_url, args.revision)
    engine = make_engine(settings.database_url)
    try:
        with engine.connect() as connection:
            revision = migrate.current_revision(connection)
    finally:
        engine.dispose()
    print(f"database migrated to revision {revision} (head {migrate.head_revision()})")
    return 0
