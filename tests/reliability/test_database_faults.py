"""Database faults: the database goes away, cuts a transaction, turns read-only, loses its connections.

Each test uses its own database (``fresh_db_url``, migrated here) and an app with its own
engine (the real pool, with its checkout check of closed connections), so nothing leaks into other tests. The
shared Postgres server is never stopped: it "goes away" behind a loopback proxy that the test
stops and starts again, or has its backends terminated with ``pg_terminate_backend``.

Expected answers (docs/reliability.md, "Database faults"):

- ingestion: 503 ``database_unavailable`` with ``Retry-After``, and nothing of the batch stored,
  except when the commit landed and only its acknowledgement was lost (then all of it is, and
  the retry the message calls safe is a no-op);
- decisions: 503 with ``Retry-After`` while the database cannot be read (the gateway token
  cannot be checked without it; the bridge then decides that step with its local baseline);
  the decision itself (policy or fallback) while it can be read but not written;
- ``/readyz``: 503 while it does not answer or cannot be written, ``/healthz`` 200 throughout;
- recovery: by itself, within a few seconds of the database coming back, no restart.
"""

from __future__ import annotations

import subprocess
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from datetime import timedelta
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import create_engine, make_url, select, text

from service.api.app import create_app
from service.config import Settings
from service.storage import migrate
from service.storage.models import Decision, Reading
from tests.conftest import ADMIN_TOKEN, POSTGRES_URL, T0, TestClient, readings_series
from tests.reliability.netfault import FaultProxy

ADMIN = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
AT = T0 + timedelta(hours=24)  # the interval after a day of readings


def stored(url: str, building_id: str) -> list[tuple[Any, ...]]:
    """Every stored reading of the building, read through a connection of our own."""
    engine = create_engine(url)
    try:
        with engine.connect() as conn:
            rows = conn.execute(
                select(Reading.ts, Reading.zone_temp_c, Reading.occupancy).where(Reading.building_id == building_id).order_by(Reading.ts)
            ).all()
        return [tuple(r) for r in rows]
    finally:
        engine.dispose()


def until(predicate: Callable[[], bool], timeout_s: float = 15.0) -> float:
    """Poll until ``predicate()``; return the seconds it took."""
    t0 = time.monotonic()
    while not predicate():
        assert time.monotonic() - t0 < timeout_s, "timed out"
        time.sleep(0.05)
    return time.monotonic() - t0


class Api:
    """A test client with a building (a day of readings) and short helpers."""

    def __init__(self, client: TestClient) -> None:
        self.client = client
        made = client.post("/v1/buildings", json={"name": "fault house", "timezone": "UTC"}, headers=ADMIN)
        assert made.status_code == 201, made.text
        self.id = made.json()["id"]
        self.headers = {"Authorization": f"Bearer {made.json()['gateway_token']}"}
        assert self.post(readings_series(96)).status_code == 200

    def post(self, rows: list[dict[str, Any]]) -> Any:
        return self.client.post(f"/v1/buildings/{self.id}/readings", json={"readings": rows}, headers=self.headers)

    def decide(self) -> Any:
        return self.client.get(f"/v1/buildings/{self.id}/decision", params={"at": AT.isoformat()}, headers=self.headers)


def new_batch() -> list[dict[str, Any]]:
    """A batch that changes a stored row and adds new ones (an INSERT and an UPDATE)."""
    return [dict(readings_series(1)[0], zone_temp_c=29.5)] + readings_series(8, start=AT)


def assert_503(response: Any) -> None:
    assert response.status_code == 503, response.text
    assert response.headers["Retry-After"] == "5"
    assert response.json()["error"]["code"] == "database_unavailable"
    assert response.json()["error"]["details"] == []


@pytest.fixture
def migrated_url(fresh_db_url: str) -> str:
    migrate.upgrade(fresh_db_url)
    return fresh_db_url


# Each fault exists on one backend: select it (the conftest's db_url is parametrised over both).
ON_POSTGRES = pytest.mark.parametrize("db_url", [pytest.param("postgres", marks=pytest.mark.postgres)], indirect=True)
ON_SQLITE = pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)


@pytest.fixture
def pg_url(migrated_url: str) -> str:
    return migrated_url


@pytest.fixture
def sqlite_url(migrated_url: str) -> str:
    return migrated_url


def app_for(settings_factory: Callable[..., Settings], url: str) -> Any:
    return create_app(settings_factory(database_url=url))


def proxied(url: str, proxy: FaultProxy, app_name: str | None = None) -> str:
    u = make_url(url).set(host="127.0.0.1", port=proxy.port)
    query = {"connect_timeout": "3"}
    if app_name:
        query["application_name"] = app_name
    return u.update_query_dict(query).render_as_string(hide_password=False)


def pg_admin(sql: str, **params: Any) -> list[tuple[Any, ...]]:
    """Run a statement on the Postgres server as the tests' superuser (autocommit)."""
    engine = create_engine(POSTGRES_URL.replace("postgresql://", "postgresql+psycopg://"), isolation_level="AUTOCOMMIT")
    try:
        with engine.connect() as conn:
            result = conn.execute(text(sql), params)
            return [tuple(r) for r in result] if result.returns_rows else []
    finally:
        engine.dispose()


# --- Postgres ----------------------------------------------------------------------------------------


@ON_POSTGRES
def test_postgres_goes_away_and_comes_back(pg_url: str, settings_factory: Callable[..., Settings]) -> None:
    upstream = make_url(pg_url).port or 5432
    with FaultProxy(upstream) as proxy, TestClient(app_for(settings_factory, proxied(pg_url, proxy))) as client:
        api = Api(client)
        assert api.decide().status_code == 200
        before = stored(pg_url, api.id)

        proxy.stop()  # the database host is gone: every connection cut, nothing listens
        assert_503(api.post(new_batch()))
        assert_503(api.decide())  # the gateway token cannot be checked: the bridge uses its local baseline
        ready = client.get("/readyz")
        assert ready.status_code == 503 and ready.json()["error"]["code"] == "database_unavailable"
        assert client.get("/healthz").status_code == 200
        assert stored(pg_url, api.id) == before  # nothing of the batch

        proxy.start()  # back on the same address: the pool reconnects by itself
        recovered_s = until(lambda: client.get("/readyz").status_code == 200)
        assert recovered_s < 10
        response = api.post(new_batch())
        assert response.status_code == 200 and response.json()["inserted"] == 8 and response.json()["updated"] == 1
        assert api.decide().status_code == 200


@ON_POSTGRES
def test_postgres_that_accepts_but_never_answers_fails_fast(pg_url: str, settings_factory: Callable[..., Settings]) -> None:
    # The engine's default connect_timeout (5 s): without it libpq waits forever and each request
    # needing a new connection holds a thread until the host answers.
    upstream = make_url(pg_url).port or 5432
    with FaultProxy(upstream) as proxy:
        url = make_url(pg_url).set(host="127.0.0.1", port=proxy.port).render_as_string(hide_password=False)
        with TestClient(app_for(settings_factory, url)) as client:
            proxy.frozen.set()
            t0 = time.monotonic()
            ready = client.get("/readyz")
            waited = time.monotonic() - t0
            assert ready.status_code == 503 and ready.json()["error"]["code"] == "database_unavailable"
            assert 3 <= waited < 15, waited
            assert client.get("/healthz").status_code == 200
            proxy.frozen.clear()
            until(lambda: client.get("/readyz").status_code == 200)


@ON_POSTGRES
@pytest.mark.parametrize("at_commit", ["before", "after"])
def test_postgres_connection_cut_at_commit(pg_url: str, settings_factory: Callable[..., Settings], at_commit: str) -> None:
    upstream = make_url(pg_url).port or 5432
    with FaultProxy(upstream) as proxy, TestClient(app_for(settings_factory, proxied(pg_url, proxy))) as client:
        api = Api(client)
        before = stored(pg_url, api.id)
        batch = new_batch()
        proxy.cut_on(b"COMMIT", before=at_commit == "before")
        response = api.post(batch)
        assert proxy.cuts == 1
        assert_503(response)
        # The service cannot tell the two cuts apart, so its message promises neither outcome.
        message = response.json()["error"]["message"]
        assert "may or may not be stored" in message and "retrying the same request is safe" in message
        after = stored(pg_url, api.id)
        if at_commit == "before":
            assert after == before  # the server never saw the COMMIT: the whole batch rolled back
        else:
            # The COMMIT reached the server, its acknowledgement did not: the whole batch is stored
            # (never a part of it). The gateway cannot tell, and re-posting is a no-op.
            assert len(after) == len(before) + 8
        retry = api.post(batch)
        assert retry.status_code == 200
        counts = retry.json()
        if at_commit == "before":
            assert (counts["inserted"], counts["updated"], counts["unchanged"]) == (8, 1, 0)
        else:
            assert (counts["inserted"], counts["updated"], counts["unchanged"]) == (0, 0, 9)
        assert len(stored(pg_url, api.id)) == len(before) + 8


@ON_POSTGRES
def test_postgres_terminated_backends_are_replaced_without_an_error(
    pg_url: str, settings_factory: Callable[..., Settings]
) -> None:
    name = f"modnn-fault-{uuid.uuid4().hex[:8]}"
    url = make_url(pg_url).update_query_dict({"application_name": name}).render_as_string(hide_password=False)
    with TestClient(app_for(settings_factory, url)) as client:
        api = Api(client)
        for round_ in range(3):
            killed = pg_admin(
                "SELECT pid, pg_terminate_backend(pid) FROM pg_stat_activity WHERE application_name = :name", name=name
            )
            assert killed, "the service had no connection to terminate"
            # pg_terminate_backend only signals: wait until those backends have exited (and so sent
            # their FATAL message and closed), as after a server restart or an operator's kill.
            pids = [pid for pid, _ in killed]
            until(lambda pids=pids: not pg_admin("SELECT pid FROM pg_stat_activity WHERE pid = ANY(:pids)", pids=pids), 10.0)
            # The checkout sees the server closed the connection (storage.db) and opens a new one.
            assert api.post(readings_series(4, start=AT + timedelta(days=round_))).status_code == 200
            assert api.decide().status_code == 200
            assert client.get("/readyz").status_code == 200


@ON_POSTGRES
def test_postgres_turned_read_only_answers_503_and_readyz_says_so(
    pg_url: str, settings_factory: Callable[..., Settings]
) -> None:
    # A failover to a standby, or an operator's default_transaction_read_only: connections still
    # work, writes fail with SQLSTATE 25006.
    name = f"modnn-fault-{uuid.uuid4().hex[:8]}"
    db = make_url(pg_url).database
    url = make_url(pg_url).update_query_dict({"application_name": name}).render_as_string(hide_password=False)
    terminate = "SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE application_name = :name"
    with TestClient(app_for(settings_factory, url)) as client:
        api = Api(client)
        before = stored(pg_url, api.id)
        try:
            pg_admin(f'ALTER DATABASE "{db}" SET default_transaction_read_only = on')
            pg_admin(terminate, name=name)  # new sessions pick the setting up
            assert_503(api.post(new_batch()))
            decision = api.decide()  # readable: the decision is served, though it cannot be recorded
            assert decision.status_code == 200, decision.text
            assert decision.json()["source"] == "fallback"
            ready = client.get("/readyz")
            assert ready.status_code == 503 and ready.json()["error"]["code"] == "database_read_only"
            assert stored(pg_url, api.id) == before
        finally:
            pg_admin(f'ALTER DATABASE "{db}" RESET default_transaction_read_only')
            pg_admin(terminate, name=name)
        until(lambda: client.get("/readyz").status_code == 200)
        assert api.post(new_batch()).status_code == 200
        assert api.decide().status_code == 200


# --- SQLite ------------------------------------------------------------------------------------------


@contextmanager
def immutable(paths: list[Path]) -> Iterator[None]:
    """Make files unwritable even for root (chattr +i), for the duration."""
    try:
        subprocess.run(["chattr", "+i", *map(str, paths)], check=True, capture_output=True)
    except (OSError, subprocess.CalledProcessError) as exc:
        pytest.skip(f"chattr +i is not available here ({exc}); the SQLite write fault needs it")
    try:
        yield
    finally:
        subprocess.run(["chattr", "-i", *map(str, paths)], check=True, capture_output=True)


@ON_SQLITE
def test_sqlite_file_unwritable_answers_503_and_recovers(
    sqlite_url: str, settings_factory: Callable[..., Settings]
) -> None:
    path = Path(make_url(sqlite_url).database or "")
    with TestClient(app_for(settings_factory, sqlite_url)) as client:
        api = Api(client)
        assert api.decide().status_code == 200
        assert client.app.state.recorder.flush()  # its record written (behind the answer)
        before = stored(sqlite_url, api.id)
        files = [p for p in (path, Path(f"{path}-wal"), Path(f"{path}-shm")) if p.exists()]
        with immutable(files):
            assert_503(api.post(new_batch()))
            decision = api.decide()  # the database still reads: the decision is served, not recorded
            assert decision.status_code == 200, decision.text
            assert client.app.state.recorder.flush()  # its record tried, and lost
            ready = client.get("/readyz")
            assert ready.status_code == 503 and ready.json()["error"]["code"] == "database_read_only"
            assert client.get(f"/v1/buildings/{api.id}/readings", headers=api.headers).status_code == 200
            assert stored(sqlite_url, api.id) == before
        assert client.get("/readyz").status_code == 200
        response = api.post(new_batch())
        assert response.status_code == 200 and response.json()["inserted"] == 8
        assert api.decide().status_code == 200
        assert client.app.state.recorder.flush()
        engine = create_engine(sqlite_url)
        with engine.connect() as conn:
            served = conn.execute(select(Decision.ts).where(Decision.building_id == api.id)).all()
        engine.dispose()
        assert len(served) == 1  # the one served while unwritable was not recorded; the next one was


@ON_SQLITE
def test_sqlite_file_gone_answers_503(settings_factory: Callable[..., Settings], tmp_path: Path) -> None:
    # The directory holding the database file is not there (a volume that did not mount).
    url = f"sqlite:///{tmp_path / 'missing' / 'modnn.db'}"
    with TestClient(create_app(settings_factory(database_url=url))) as client:
        ready = client.get("/readyz")
        assert ready.status_code == 503 and ready.json()["error"]["code"] == "database_unavailable"
        assert_503(client.post("/v1/buildings/x/readings", json={"readings": readings_series(1)}, headers=ADMIN))
        assert_503(client.get("/v1/buildings/x/decision", params={"at": T0.isoformat()}, headers={"Authorization": "Bearer mgw_x"}))


def test_a_write_lock_held_past_the_busy_timeout_answers_503_database_busy(tmp_path, monkeypatch) -> None:
    """SQLite: another process holds the write lock longer than the busy timeout. Ingestion answers
    503 database_busy (not database_unavailable) with a short Retry-After and a message that says a
    retry is safe; nothing is stored, and once the lock is released the same request is accepted."""
    import sqlite3

    from service.storage import db

    monkeypatch.setattr(db, "SQLITE_BUSY_TIMEOUT_MS", 300)
    path = tmp_path / "busy.db"
    url = f"sqlite:///{path}"
    migrate.upgrade(url)
    app = create_app(Settings(_env_file=None, database_url=url, admin_token=ADMIN_TOKEN, env="development",  # type: ignore[call-arg]
                              scheduler_in_process=False, rate_limit_per_s=0))
    rows = readings_series(4)
    with TestClient(app) as client:
        made = client.post("/v1/buildings", json={"name": "busy", "timezone": "UTC"}, headers=ADMIN).json()
        gateway = {"Authorization": f"Bearer {made['gateway_token']}"}
        holder = sqlite3.connect(path, isolation_level=None)
        holder.execute("BEGIN IMMEDIATE")  # another writer, holding the lock
        try:
            t0 = time.monotonic()
            r = client.post(f"/v1/buildings/{made['id']}/readings", json={"readings": rows}, headers=gateway)
            waited = time.monotonic() - t0
        finally:
            holder.execute("ROLLBACK")
            holder.close()
        assert r.status_code == 503, r.text
        error = r.json()["error"]
        assert error["code"] == "database_busy" and "retrying the same request is safe" in error["message"], error
        assert r.headers["Retry-After"] == "1"
        assert waited >= 0.25  # it waited for the lock (the busy timeout) before answering
        assert stored(url, made["id"]) == []
        r = client.post(f"/v1/buildings/{made['id']}/readings", json={"readings": rows}, headers=gateway)
        assert r.status_code == 200, r.text
    assert len(stored(url, made["id"])) == 4
