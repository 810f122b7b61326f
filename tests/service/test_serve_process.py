"""`modnn serve` as a real process: migrate, listen on a free port, ingest over a real socket, read back."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

from tests.conftest import ADMIN_TOKEN, readings_series

REPO = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_healthy(base: str, proc: subprocess.Popen[bytes], timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(
                f"modnn serve exited with {proc.returncode}: {proc.stderr.read().decode() if proc.stderr else ''}"
            )
        try:
            if httpx.get(f"{base}/healthz", timeout=1.0).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.1)
    raise AssertionError("modnn serve did not answer /healthz in time")


def test_serve_ingests_over_a_real_socket(db_url: str, fresh_db_url: str) -> None:
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("MODNN_")}
    # A fresh database: `serve` must migrate it itself before answering.
    env.update(MODNN_DATABASE_URL=fresh_db_url, MODNN_ADMIN_TOKEN=ADMIN_TOKEN, MODNN_ENV="production")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "service.cli",
            "serve",
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
            "--log-level",
            "warning",
        ],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    base = f"http://127.0.0.1:{port}"
    try:
        wait_healthy(base, proc)
        with httpx.Client(base_url=base, timeout=10.0) as http:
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
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    stderr = proc.stderr.read().decode() if proc.stderr else ""
    # uvicorn shuts down gracefully on SIGTERM, then re-raises the signal: -15 is a clean exit.
    assert proc.returncode in (0, -signal.SIGTERM), stderr
    assert "Traceback" not in stderr, stderr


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
