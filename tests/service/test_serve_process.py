"""`modnn serve` as a real process: migrate, listen on a free port, ingest over a real socket, read back."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import httpx

from tests.conftest import ADMIN_TOKEN, readings_series
from tests.procs import REPO, ServeProcess, service_env


def test_serve_ingests_over_a_real_socket(db_url: str, fresh_db_url: str, tmp_path: Path) -> None:
    # A fresh database: `serve` must migrate it itself before answering.
    server = ServeProcess(service_env(fresh_db_url, ADMIN_TOKEN), tmp_path / "serve.log", access_log=True)
    with server:
        with httpx.Client(base_url=server.base, timeout=10.0) as http:
            assert http.get("/readyz").json()["status"] == "ready"
            created = http.post(
                "/v1/buildings",
                json={"name": "real", "timezone": "Etc/GMT+7"},
                headers={"Authorization": f"Bearer {ADMIN_TOKEN}"},
            )
            assert created.status_code == 201
            building = created.json()
            gateway = {"Authorization": f"Bearer {building['gateway_token']}"}
            rows = readings_series(4)
            posted = http.post(
                f"/v1/buildings/{building['id']}/readings", json={"readings": rows}, headers=gateway
            )
            assert posted.json() == {"inserted": 4, "updated": 0, "unchanged": 0, "training_run": None}
            got = http.get(f"/v1/buildings/{building['id']}/readings", headers=gateway).json()["readings"]
            assert [r["zone_temp_c"] for r in got] == [r["zone_temp_c"] for r in rows]
            assert got[0]["timestamp"] == "2024-06-01T00:00:00Z"
    returncode = server.stop()
    log = server.log()
    # uvicorn shuts down gracefully on SIGTERM, then re-raises the signal: -15 is a clean exit.
    assert returncode in (0, -signal.SIGTERM), log
    assert "Traceback" not in log, log


def test_serve_refuses_production_with_placeholder_token(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MODNN_")}
    env.update(
        MODNN_DATABASE_URL=f"sqlite:///{tmp_path / 'x.db'}",
        MODNN_ENV="production",
        MODNN_ADMIN_TOKEN="changethis",
    )
    result = subprocess.run(
        [sys.executable, "-m", "service.cli", "serve", "--port", "1"],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2
    assert "MODNN_ADMIN_TOKEN" in result.stderr
    assert not (tmp_path / "x.db").exists()  # refused before touching the database


def test_migrate_command(fresh_db_url: str) -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MODNN_")}
    result = subprocess.run(
        [sys.executable, "-m", "service.cli", "migrate", "--database-url", fresh_db_url],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 0, result.stderr
    from service.storage import migrate

    head = migrate.head_revision()
    assert f"database migrated to revision {head} (head {head})" in result.stdout
