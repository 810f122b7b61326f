"""service.procs: a real `modnn serve` started, waited for and stopped through ServeProcess, on SQLite."""

from __future__ import annotations

import signal
from pathlib import Path

import httpx
import pytest

from service.procs import REPO, ServeProcess, ServiceProcessError, service_env
from tests.conftest import ADMIN_TOKEN


def _sqlite(tmp_path: Path) -> str:
    return f"sqlite:///{tmp_path / 'procs.db'}"


def test_repo_is_the_directory_holding_the_service_package() -> None:
    assert (REPO / "service" / "procs.py").is_file()


def test_service_env_drops_the_callers_modnn_settings(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MODNN_TRAINING_KINDS", "lstm")
    monkeypatch.setenv("PROCS_TEST_KEPT", "yes")
    env = service_env("sqlite:///x.db", ADMIN_TOKEN, MODNN_RATE_LIMIT_PER_S="0")
    assert "MODNN_TRAINING_KINDS" not in env
    assert env["PROCS_TEST_KEPT"] == "yes"
    assert env["MODNN_DATABASE_URL"] == "sqlite:///x.db"
    assert env["MODNN_ADMIN_TOKEN"] == ADMIN_TOKEN
    assert env["MODNN_ENV"] == "production"
    assert env["MODNN_RATE_LIMIT_PER_S"] == "0"


def test_serve_answers_and_stops(tmp_path: Path) -> None:
    log = tmp_path / "serve.log"
    server = ServeProcess(service_env(_sqlite(tmp_path), ADMIN_TOKEN, MODNN_SCHEDULER_IN_PROCESS="false"), log)
    with server:
        assert server.proc is not None and server.proc.poll() is None
        assert httpx.get(f"{server.base}/healthz", timeout=10.0).status_code == 200
    # Left the block: stopped and reaped; stop() again returns the same exit code.
    assert server.proc.returncode is not None
    code = server.stop()
    # uvicorn shuts down gracefully on SIGTERM, then re-raises the signal: -15 is a clean exit.
    assert code in (0, -signal.SIGTERM), server.log()
    assert code == server.proc.returncode
    assert "Traceback" not in server.log(), server.log()


def test_a_child_that_exits_at_once_raises_with_its_log_tail(tmp_path: Path) -> None:
    # Production with the placeholder token: `modnn serve` refuses its settings and exits 2.
    server = ServeProcess(service_env(_sqlite(tmp_path), "changethis"), tmp_path / "serve.log", timeout_s=60.0)
    with pytest.raises(ServiceProcessError, match="exited with 2") as raised:
        server.start()
    err = raised.value
    assert isinstance(err, RuntimeError)
    assert "invalid settings" in err.log_tail and "MODNN_ADMIN_TOKEN" in err.log_tail
    assert err.log_tail in str(err)  # the message carries the tail
    assert err.log_path == tmp_path / "serve.log"
    assert server.stop() == 2
    assert not (tmp_path / "procs.db").exists()  # refused before touching the database


def test_a_child_that_never_answers_is_stopped_and_raises(tmp_path: Path) -> None:
    env = service_env(_sqlite(tmp_path), ADMIN_TOKEN, MODNN_SCHEDULER_IN_PROCESS="false")
    server = ServeProcess(env, tmp_path / "serve.log", ready_path="/no-such-path", timeout_s=3.0)
    with pytest.raises(ServiceProcessError, match="did not answer /no-such-path within 3 s"):
        server.start()
    assert server.proc is not None and server.proc.returncode is not None  # stopped, not left running
