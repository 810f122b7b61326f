"""Fixtures of the scale tests: one fresh Postgres database, migrated, for a whole deployment of processes.

The database comes from tests/conftest.py's helpers (a uniquely named database on the server at
127.0.0.1:5432 or ``MODNN_TEST_POSTGRES_URL``, dropped afterwards); without a Postgres server
the tests are skipped with the reason. These tests are Postgres-only: several API replicas and
workers on one database is the Postgres deployment (docs/capacity.md says what SQLite supports).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest

from service.storage import migrate
from tests.conftest import _create_postgres_database, _drop_postgres_database


@pytest.fixture(scope="module")
def pg_url(_postgres_checked: Callable[[], None]) -> Iterator[str]:
    """URL of a brand-new Postgres database migrated to head (dropped after the test)."""
    _postgres_checked()
    url = _create_postgres_database()
    try:
        migrate.upgrade(url)
        yield url
    finally:
        _drop_postgres_database(url)
