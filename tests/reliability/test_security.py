"""Security properties: hashed tokens compared in constant time, no token in logs, CORS off, limits.

Covered elsewhere and referenced from docs/reliability.md: the refusal of a missing/placeholder/
short admin token outside development (tests/service/test_config.py and, for the real process,
tests/service/test_serve_process.py::test_serve_refuses_production_with_placeholder_token);
body and batch size limits (tests/service/test_readings_api.py); the per-token rate limit
(tests/reliability/test_rate_limit.py).
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx
import pytest
from sqlalchemy import Engine, inspect, text

from service.api.app import create_app
from service.domain import security
from tests.conftest import ADMIN_TOKEN, T0, TestClient, readings_series
from tests.reliability.netfault import REPO, free_port, serve_env, start_serve, stop_process, wait_ready


def all_text_in_database(engine: Engine) -> str:
    """Every value of every table, as one string."""
    parts: list[str] = []
    with engine.connect() as conn:
        for table in inspect(conn).get_table_names():
            for row in conn.execute(text(f'SELECT * FROM "{table}"')):
                parts.extend(repr(v) for v in row)
    return "\n".join(parts)


def test_gateway_tokens_are_stored_only_as_their_sha256(client: TestClient, make_building: Any, engine: Engine) -> None:
    b = make_building()
    assert b.token.startswith("mgw_") and len(b.token) >= 40  # 256 random bits
    dump = all_text_in_database(engine)
    assert b.token not in dump
    assert b.token[4:] not in dump
    assert hashlib.sha256(b.token.encode()).hexdigest() in dump
    assert ADMIN_TOKEN not in dump
    # Shown once: no later answer carries it.
    for url in (b.url(), "/v1/buildings"):
        for headers in (b.headers, {"Authorization": f"Bearer {ADMIN_TOKEN}"}):
            assert b.token not in client.get(url, headers=headers).text


def test_tokens_are_compared_in_constant_time(client: TestClient, make_building: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    b = make_building()
    calls: list[tuple[bytes, bytes]] = []
    real = security.hmac.compare_digest

    def spy(a: Any, b_: Any) -> bool:
        calls.append((a, b_))
        return real(a, b_)

    monkeypatch.setattr(security.hmac, "compare_digest", spy)
    assert client.get("/v1/buildings", headers={"Authorization": f"Bearer {ADMIN_TOKEN}"}).status_code == 200
    assert (ADMIN_TOKEN.encode(), ADMIN_TOKEN.encode()) in calls  # the admin token: hmac.compare_digest
    calls.clear()
    assert client.get(b.url(), headers=b.headers).status_code == 200
    # The gateway token: compared with the admin token, then found by its hash and the hash compared.
    digest = hashlib.sha256(b.token.encode()).hexdigest().encode()
    assert (digest, digest) in calls
    calls.clear()
    assert client.get(b.url(), headers={"Authorization": "Bearer mgw_wrong"}).status_code == 401
    assert calls  # a wrong token goes through the same comparisons


def test_settings_errors_do_not_print_the_secret(monkeypatch: pytest.MonkeyPatch) -> None:
    from pydantic import ValidationError

    from service.config import Settings

    for name in [n for n in os.environ if n.startswith("MODNN_")]:
        monkeypatch.delenv(name)
    with pytest.raises(ValidationError) as refused:
        Settings(_env_file=None, env="production", admin_token="short-secret")  # type: ignore[call-arg]
    assert "MODNN_ADMIN_TOKEN" in str(refused.value) and "short-secret" not in str(refused.value)
    with pytest.raises(ValidationError) as bad:
        Settings(_env_file=None, database_url="postgresql://u:hunter2@db/x", rate_limit_burst=0)  # type: ignore[call-arg]
    assert "hunter2" not in str(bad.value)


def test_production_refusal_names_the_variable_but_not_the_token(tmp_path: Path) -> None:
    env = serve_env(f"sqlite:///{tmp_path / 'x.db'}", "short-secret")
    result = subprocess.run([sys.executable, "-m", "service.cli", "serve", "--port", "1"], cwd=REPO, env=env,
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    assert "MODNN_ADMIN_TOKEN" in result.stderr and "short-secret" not in result.stderr + result.stdout


def test_no_token_in_the_logs_of_a_real_server(db_url: str, tmp_path: Path) -> None:
    """Debug logging and the access log on; requests with every kind of token, good and bad, and errors."""
    port = free_port()
    log = tmp_path / "serve.log"
    proc = start_serve(port, serve_env(db_url, ADMIN_TOKEN), log, log_level="debug", access_log=True)
    wrong = "mgw_" + "Z" * 43
    try:
        base = f"http://127.0.0.1:{port}"
        wait_ready(base, proc, log)
        admin = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
        with httpx.Client(base_url=base, timeout=10) as http:
            made = http.post("/v1/buildings", json={"name": "log house", "timezone": "UTC"}, headers=admin).json()
            token, bid = made["gateway_token"], made["id"]
            gw = {"Authorization": f"Bearer {token}"}
            other = http.post("/v1/buildings", json={"name": "other", "timezone": "UTC"}, headers=admin).json()
            calls = [
                ("POST", f"/v1/buildings/{bid}/readings", gw, {"readings": readings_series(8)}),
                ("POST", f"/v1/buildings/{bid}/readings", gw, {"readings": [{"timestamp": "bad"}]}),  # 422
                ("GET", f"/v1/buildings/{bid}/decision?at={T0.isoformat().replace('+', '%2B')}", gw, None),
                ("GET", f"/v1/buildings/{bid}/readings", {"Authorization": f"Bearer {wrong}"}, None),  # 401
                ("GET", f"/v1/buildings/{other['id']}/readings", gw, None),  # 403: another building's token
                ("GET", f"/v1/buildings/{bid}", {"Authorization": f"Basic {token}"}, None),  # 401
                ("GET", f"/v1/buildings/{bid}/models/1", gw, None),  # 403: admin only
                ("GET", "/v1/buildings/nope", admin, None),  # 404
                ("GET", "/v1/dashboard/buildings", admin, None),
            ]
            for method, url, headers, body in calls:
                http.request(method, url, headers=headers, json=body)
        time.sleep(0.3)
    finally:
        stop_process(proc)
    logged = log.read_text()
    assert "GET /v1/buildings/nope" in logged  # the access log was on
    secrets = {"admin": ADMIN_TOKEN, "gateway": token, "other gateway": other["gateway_token"], "wrong": wrong}
    for name, secret in secrets.items():
        assert secret not in logged, f"the {name} token appears in the log"
        assert secret[8:30] not in logged, f"a part of the {name} token appears in the log"


def test_cors_is_off_by_default(settings_factory: Any, engine: Engine) -> None:
    app = create_app(settings_factory(), engine=engine)
    with TestClient(app) as client:
        preflight = client.options(
            "/v1/buildings", headers={"Origin": "https://evil.example", "Access-Control-Request-Method": "POST"}
        )
        assert "access-control-allow-origin" not in preflight.headers
        simple = client.get("/healthz", headers={"Origin": "https://evil.example"})
        assert "access-control-allow-origin" not in simple.headers


def test_cors_allows_only_the_configured_origins(settings_factory: Any, engine: Engine) -> None:
    app = create_app(settings_factory(cors_origins=["https://ops.example"]), engine=engine)
    with TestClient(app) as client:
        ok = client.get("/healthz", headers={"Origin": "https://ops.example"})
        assert ok.headers["access-control-allow-origin"] == "https://ops.example"
        assert "access-control-allow-credentials" not in ok.headers  # bearer tokens, no cookies
        other = client.get("/healthz", headers={"Origin": "https://evil.example"})
        assert "access-control-allow-origin" not in other.headers


def test_default_body_limit_refuses_a_9_mib_body_before_reading_it(client: TestClient, make_building: Any) -> None:
    b = make_building()
    body = b'{"readings": [' + b" " * (9 * 1024 * 1024) + b"]}"
    response = client.post(b.url("/readings"), content=body, headers={**b.headers, "Content-Type": "application/json"})
    assert response.status_code == 413
    assert response.json()["error"]["code"] == "payload_too_large"
    assert "8388608" in response.json()["error"]["message"]
