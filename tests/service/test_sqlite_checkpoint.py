"""SQLite's WAL checkpoints in a thread of the API process (storage.db.SqliteCheckpointer), not in commits."""

from __future__ import annotations

import logging
import sqlite3
import threading
import time
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from service.api.app import create_app
from service.storage import migrate
from service.storage.db import SQLITE_AUTOCHECKPOINT_BACKSTOP_PAGES, SqliteCheckpointer, make_engine
from tests.conftest import ADMIN_TOKEN


def _in_the_database_file(path: Path) -> int | None:
    """Rows of table t in the database file itself, the WAL not read (None: no table there yet)."""
    with sqlite3.connect(f"file:{path}?immutable=1", uri=True) as conn:
        try:
            return int(conn.execute("SELECT count(*) FROM t").fetchone()[0])
        except sqlite3.OperationalError:
            return None


def _wait(condition, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.02)
    return False


def test_the_checkpointer_copies_what_commits_left_in_the_wal(tmp_path: Path) -> None:
    path = tmp_path / "c.db"
    engine = make_engine(f"sqlite:///{path}")
    checkpointer = SqliteCheckpointer(engine, 0.05)
    try:
        with engine.begin() as conn:
            conn.exec_driver_sql("CREATE TABLE t (x BLOB)")
        # ~6 MiB in 40 commits: past SQLite's default of 1000 WAL pages, which the connections' backstop
        # raises, so no commit checkpointed.
        for _ in range(40):
            with engine.begin() as conn:
                conn.exec_driver_sql("WITH RECURSIVE n(i) AS (SELECT 1 UNION ALL SELECT i + 1 FROM n WHERE i < 80) "
                                     "INSERT INTO t SELECT randomblob(2000) FROM n")
        with engine.connect() as conn:
            assert conn.exec_driver_sql("PRAGMA wal_autocheckpoint").scalar() == SQLITE_AUTOCHECKPOINT_BACKSTOP_PAGES
        assert (path.parent / "c.db-wal").stat().st_size > 1000 * 4096
        assert _in_the_database_file(path) is None
        checkpointer.start()
        assert _wait(lambda: checkpointer.checkpoints >= 1)
        assert _in_the_database_file(path) == 3200
    finally:
        checkpointer.stop()
        engine.dispose()


def test_a_missing_database_file_is_not_created_and_the_thread_keeps_going(tmp_path: Path, caplog) -> None:
    path = tmp_path / "gone.db"
    engine = make_engine(f"sqlite:///{path}")
    with engine.connect():
        pass
    engine.dispose()
    for suffix in ("", "-wal", "-shm"):
        Path(f"{path}{suffix}").unlink(missing_ok=True)
    checkpointer = SqliteCheckpointer(engine, 0.05)
    with caplog.at_level(logging.WARNING, logger="service.storage.db"):
        checkpointer.start()
        assert _wait(lambda: caplog.text.count("checkpoint") >= 2)
    checkpointer.stop()
    assert "unable to open database file" in caplog.text and "Traceback" not in caplog.text
    assert not path.exists()
    assert checkpointer._thread is not None and not checkpointer._thread.is_alive()


def test_the_api_process_runs_it_on_sqlite_only_when_asked(tmp_path: Path, settings_factory) -> None:
    for period, running in ((0.05, True), (0.0, False)):
        settings = settings_factory(database_url=f"sqlite:///{tmp_path / f'api{period}.db'}",
                                    sqlite_checkpoint_s=period)
        migrate.upgrade(settings.database_url)
        app = create_app(settings)
        with TestClient(app) as client:
            assert client.get("/healthz", headers={"Authorization": f"Bearer {ADMIN_TOKEN}"}).status_code == 200
            names = {t.name for t in threading.enumerate()}
            assert ("modnn-sqlite-checkpoint" in names) is running
        assert "modnn-sqlite-checkpoint" not in {t.name for t in threading.enumerate()}


def test_it_refuses_what_is_not_a_sqlite_file() -> None:
    with pytest.raises(ValueError):
        SqliteCheckpointer(make_engine("sqlite://"), 1.0)
    with pytest.raises(ValueError):
        SqliteCheckpointer(make_engine("sqlite:///x.db"), 0.0)
