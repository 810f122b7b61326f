"""Shared fixtures: databases (SQLite file and the local Postgres), the app, a client, buildings.

``db_url`` is parametrised sqlite/postgres at session scope: each backend gets one
database built by the migrations (not ``create_all``), and every test leaves it
empty again (``engine`` deletes all rows of every table on ``Base.metadata``
afterwards, so later issues' tables are covered once their models exist). The
Postgres database has a unique name and is dropped at the end; Postgres tests are
skipped, with the reason, only when the server does not answer.

Set ``MODNN_TEST_POSTGRES_URL`` to use another server (default: the local one).
"""

from __future__ import annotations

import os
import uuid
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import Any

import pytest
from sqlalchemy import Engine, make_url
from sqlalchemy.orm import Session

with warnings.catch_warnings():
    # Starlette nags about httpx vs httpx2 on import; the test client works the same.
    warnings.simplefilter("ignore")
    from fastapi.testclient import TestClient

from fastapi import FastAPI

import service.storage.models  # noqa: F401  (every table on Base.metadata)
from service.api.app import create_app
from service.config import Settings
from service.storage import migrate
from service.storage.base import Base
from service.storage.db import make_engine, make_sessionmaker

ADMIN_TOKEN = "test-admin-token-0123456789abcdef"
POSTGRES_URL = os.environ.get(
    "MODNN_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/postgres"
)
BACKENDS = ["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)]
T0 = datetime(2024, 6, 1, 0, 0, tzinfo=UTC)  # a grid-aligned start for test series


# --- databases ------------------------------------------------------------------------------


def _postgres_problem() -> str | None:
    """Return why the Postgres server cannot be used, or None if it answers."""
    import psycopg

    url = make_url(POSTGRES_URL)
    try:
        with psycopg.connect(_libpq(url), connect_timeout=3):
            return None
    except psycopg.Error as exc:
        return f"Postgres at {url.host}:{url.port} does not answer ({exc.__class__.__name__}: {exc})".strip()


def _libpq(url: Any, database: str | None = None) -> str:
    parts = {
        "host": url.host or "127.0.0.1",
        "port": url.port or 5432,
        "user": url.username or "postgres",
        "dbname": database or url.database or "postgres",
    }
    if url.password:
        parts["password"] = url.password
    return " ".join(f"{k}={v}" for k, v in parts.items())


def _create_postgres_database() -> str:
    import psycopg

    url = make_url(POSTGRES_URL)
    name = f"modnn_test_{uuid.uuid4().hex[:12]}"
    with psycopg.connect(_libpq(url), autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    return url.set(drivername="postgresql+psycopg", database=name).render_as_string(hide_password=False)


def _drop_postgres_database(db_url: str) -> None:
    import psycopg

    name = make_url(db_url).database
    with psycopg.connect(_libpq(make_url(POSTGRES_URL)), autocommit=True) as conn:
        conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


@pytest.fixture(scope="session")
def _postgres_checked() -> Callable[[], None]:
    problem = _postgres_problem()

    def require() -> None:
        if problem:
            pytest.skip(f"{problem}; the Postgres half of the suite needs it")

    return require


def _new_database(
    kind: str, tmp_dir: Any, require_postgres: Callable[[], None]
) -> tuple[str, Callable[[], None]]:
    """Create an empty database of this kind; return its URL and a function that removes it."""
    if kind == "sqlite":
        path = tmp_dir / f"modnn-{uuid.uuid4().hex[:8]}.db"
        return f"sqlite:///{path}", lambda: None
    require_postgres()
    url = _create_postgres_database()
    return url, lambda: _drop_postgres_database(url)


@pytest.fixture(scope="session", params=BACKENDS)
def db_url(
    request: pytest.FixtureRequest,
    tmp_path_factory: pytest.TempPathFactory,
    _postgres_checked: Callable[[], None],
) -> Iterator[str]:
    """URL of a database migrated to head, one per backend and test session."""
    url, remove = _new_database(request.param, tmp_path_factory.mktemp("db"), _postgres_checked)
    try:
        migrate.upgrade(url)
        yield url
    finally:
        remove()


@pytest.fixture
def fresh_db_url(db_url: str, tmp_path: Any, _postgres_checked: Callable[[], None]) -> Iterator[str]:
    """URL of a brand-new, EMPTY (unmigrated) database of the same backend as ``db_url``."""
    kind = "sqlite" if db_url.startswith("sqlite") else "postgres"
    url, remove = _new_database(kind, tmp_path, _postgres_checked)
    try:
        yield url
    finally:
        remove()


@pytest.fixture(scope="session")
def _session_engine(db_url: str) -> Iterator[Engine]:
    engine = make_engine(db_url)
    yield engine
    engine.dispose()


@pytest.fixture
def engine(_session_engine: Engine) -> Iterator[Engine]:
    """The backend's engine; every row the test wrote is deleted afterwards."""
    yield _session_engine
    with _session_engine.begin() as conn:
        for table in reversed(Base.metadata.sorted_tables):
            conn.execute(table.delete())


@pytest.fixture
def session(engine: Engine) -> Iterator[Session]:
    """A session on the test database."""
    with make_sessionmaker(engine)() as s:
        yield s


@pytest.fixture
def backend(db_url: str) -> str:
    """Return "sqlite" or "postgres"."""
    return "sqlite" if db_url.startswith("sqlite") else "postgres"


# --- app and client ---------------------------------------------------------------------------


@pytest.fixture
def settings_factory(db_url: str, monkeypatch: pytest.MonkeyPatch) -> Callable[..., Settings]:
    """Build Settings for the test database, ignoring any MODNN_* of the machine's environment."""
    for name in list(os.environ):
        if name.startswith("MODNN_"):
            monkeypatch.delenv(name)

    def make(**overrides: Any) -> Settings:
        values: dict[str, Any] = {
            "database_url": db_url,
            "admin_token": ADMIN_TOKEN,
            "env": "development",
            "scheduler_in_process": False,
            # The app's start-up warm-up thread imports torch and compiles kernels beside the test: in a
            # process's first tests it held the GIL long enough to run decisions past 100-500 ms budgets.
            "serving_warm_up": False,
        }
        values.update(overrides)
        return Settings(_env_file=None, **values)  # type: ignore[call-arg]

    return make


@pytest.fixture
def settings(settings_factory: Callable[..., Settings]) -> Settings:
    """Settings for the test database."""
    return settings_factory()


@pytest.fixture
def app(settings: Settings, engine: Engine) -> FastAPI:
    """The app on the test database (sharing the test engine)."""
    return create_app(settings, engine=engine)


@pytest.fixture
def client(app: FastAPI) -> Iterator[TestClient]:
    """A test client of ``app``."""
    with TestClient(app) as c:
        yield c


@pytest.fixture
def admin_token() -> str:
    """The admin token the test settings use."""
    return ADMIN_TOKEN


@pytest.fixture
def admin_headers() -> dict[str, str]:
    """Authorization headers with the admin token."""
    return {"Authorization": f"Bearer {ADMIN_TOKEN}"}


@dataclass(frozen=True)
class CreatedBuilding:
    """A building made through the API, with its gateway token and headers."""

    id: str
    token: str
    body: dict[str, Any]

    @property
    def headers(self) -> dict[str, str]:
        """Authorization headers with this building's gateway token."""
        return {"Authorization": f"Bearer {self.token}"}

    def url(self, suffix: str = "") -> str:
        """Return ``/v1/buildings/{id}`` + suffix."""
        return f"/v1/buildings/{self.id}{suffix}"


@pytest.fixture
def make_building(client: TestClient, admin_headers: dict[str, str]) -> Callable[..., CreatedBuilding]:
    """Create a building through the API (defaults: the testbed's settings)."""

    def make(name: str = "test house", timezone: str = "Etc/GMT+7", **extra: Any) -> CreatedBuilding:
        response = client.post(
            "/v1/buildings", json={"name": name, "timezone": timezone, **extra}, headers=admin_headers
        )
        assert response.status_code == 201, response.text
        body = response.json()
        return CreatedBuilding(id=body["id"], token=body["gateway_token"], body=body)

    return make


def reading(ts: datetime, **overrides: Any) -> dict[str, Any]:
    """Return one valid reading as JSON (values derived from the time, so series are distinguishable)."""
    step = int((ts - T0).total_seconds() // 900)
    values: dict[str, Any] = {
        "timestamp": ts.isoformat(),
        "zone_temp_c": 22.0 + (step % 40) / 10,
        "outdoor_temp_c": 25.0 + (step % 17) / 2,
        "solar_w_m2": float((step * 37) % 900),
        "occupancy": (step % 5) / 4,
        "hvac_power_w": -1500.0 - (step % 11) * 100,
        "supply_airflow_m3s": 0.01 * (step % 17),
    }
    values.update(overrides)
    return values


def readings_series(n: int, start: datetime = T0, **overrides: Any) -> list[dict[str, Any]]:
    """Return ``n`` consecutive valid readings on the 15-minute grid from ``start``."""
    return [reading(start + timedelta(minutes=15 * i), **overrides) for i in range(n)]


@pytest.fixture
def make_readings() -> Callable[..., list[dict[str, Any]]]:
    """The :func:`readings_series` builder (``make_readings(n, start=T0, **overrides)``)."""
    return readings_series
