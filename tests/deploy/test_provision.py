"""`modnn-bridge provision` and `run --credentials`: create once, reuse, refuse stale files.

The HTTP side is an ``httpx.MockTransport`` standing in for the service's three endpoints
(``/readyz``, ``GET/POST /v1/buildings``, ``GET /v1/buildings/{id}``); the real service is
exercised by the compose-topology test. ``run --credentials`` is checked end to end against
the bridge tests' fake gateway server with a one-day EnergyPlus run.
"""

from __future__ import annotations

import json
import os
import stat
from datetime import date
from pathlib import Path
from typing import Any

import httpx
import pytest

from simulator_bridge import cli
from simulator_bridge.provision import (
    Credentials,
    CredentialsError,
    ProvisionError,
    etc_zone,
    load_credentials,
    provision,
    save_credentials,
)
from tests.bridge.fake_service import FakeService

ADMIN = "admin-token-for-provision-tests"


class FakeApi:
    """The service's building endpoints, in memory; ``ready_after`` readiness probes answer 503 first."""

    def __init__(self, ready_after: int = 0) -> None:
        self.ready_after = ready_after
        self.buildings: dict[str, dict[str, Any]] = {}
        self.calls: list[tuple[str, str]] = []

    def handler(self, request: httpx.Request) -> httpx.Response:
        self.calls.append((request.method, request.url.path))
        auth = request.headers.get("Authorization", "")
        path = request.url.path
        if path == "/readyz":
            if self.ready_after > 0:
                self.ready_after -= 1
                return httpx.Response(503, json={"error": {"code": "not_migrated", "message": "run migrate"}})
            return httpx.Response(200, json={"status": "ready"})
        if path == "/v1/buildings":
            if auth != f"Bearer {ADMIN}":
                return httpx.Response(401, json={"error": {"code": "invalid_token", "message": "unknown or revoked token"}})
            if request.method == "GET":
                return httpx.Response(200, json={"buildings": list(self.buildings.values())})
            body = json.loads(request.content)
            bid = f"b{len(self.buildings) + 1}"
            self.buildings[bid] = {"id": bid, "name": body["name"], "timezone": body["timezone"]}
            return httpx.Response(201, json={**self.buildings[bid], "gateway_token": f"mgw_{bid}"})
        bid = path.rsplit("/", 1)[-1]
        if bid in self.buildings and auth == f"Bearer mgw_{bid}":
            return httpx.Response(200, json=self.buildings[bid])
        return httpx.Response(401, json={"error": {"code": "invalid_token", "message": "unknown or revoked token"}})

    def provision(self, path: Path, **overrides: Any):
        values: dict[str, Any] = {
            "service_url": "http://svc:8000",
            "admin_token": ADMIN,
            "name": "house A",
            "timezone": "Etc/GMT+7",
            "credentials_path": path,
            "wait_s": 5.0,
            "poll_s": 0.01,
            "transport": httpx.MockTransport(self.handler),
        }
        values.update(overrides)
        return provision(**values)


def test_creates_once_then_reuses_the_file(tmp_path: Path) -> None:
    api = FakeApi()
    path = tmp_path / "vol" / "credentials.json"
    first = api.provision(path)
    assert first.created and first.credentials.building_id == "b1"
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    stored = json.loads(path.read_text())
    assert stored["building_id"] == "b1" and stored["gateway_token"] == "mgw_b1"
    assert stored["timezone"] == "Etc/GMT+7" and stored["service_url"] == "http://svc:8000"
    assert [p.name for p in path.parent.iterdir()] == ["credentials.json"]  # no temporary file left

    second = api.provision(path)
    assert not second.created and second.credentials == first.credentials
    assert len(api.buildings) == 1
    assert ("GET", "/v1/buildings/b1") in api.calls  # the reused token was checked against the service


def test_waits_for_readiness(tmp_path: Path) -> None:
    api = FakeApi(ready_after=3)
    messages: list[str] = []
    result = api.provision(tmp_path / "c.json", progress=messages.append)
    assert result.created
    assert api.calls[:4] == [("GET", "/readyz")] * 4
    assert len(messages) == 1 and "HTTP 503: run migrate" in messages[0]


def test_not_ready_in_time_fails_and_creates_nothing(tmp_path: Path) -> None:
    api = FakeApi(ready_after=10**6)
    with pytest.raises(ProvisionError, match=r"not ready after 0 s \(HTTP 503: run migrate\)"):
        api.provision(tmp_path / "c.json", wait_s=0.0)
    assert not api.buildings and not (tmp_path / "c.json").exists()


def test_a_file_the_service_no_longer_accepts_fails_loudly(tmp_path: Path) -> None:
    path = tmp_path / "c.json"
    save_credentials(path, Credentials(building_id="gone", gateway_token="mgw_gone"))
    api = FakeApi()
    with pytest.raises(ProvisionError, match="does not accept the credentials .* was its database reset"):
        api.provision(path)
    assert not api.buildings  # never a silent second building


def test_wrong_admin_token_is_reported(tmp_path: Path) -> None:
    api = FakeApi()
    with pytest.raises(ProvisionError, match="POST /v1/buildings failed: HTTP 401: unknown or revoked token"):
        api.provision(tmp_path / "c.json", admin_token="wrong")
    assert not (tmp_path / "c.json").exists()


def test_a_lost_file_creates_a_second_building_and_warns(tmp_path: Path) -> None:
    api = FakeApi()
    api.provision(tmp_path / "c.json")
    (tmp_path / "c.json").unlink()
    messages: list[str] = []
    again = api.provision(tmp_path / "c.json", progress=messages.append)
    assert again.created and again.credentials.building_id == "b2"
    assert any("exists already (b1)" in m for m in messages)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("not json", "is unreadable"),
        ("[1, 2]", "is not a JSON object"),
        ('{"building_id": "b1"}', "lacks gateway_token"),
    ],
)
def test_unusable_files_say_delete_it(tmp_path: Path, content: str, message: str) -> None:
    path = tmp_path / "c.json"
    path.write_text(content)
    with pytest.raises(CredentialsError, match=f"{message}.*delete it to provision again"):
        load_credentials(path)


def test_etc_zone_uses_the_posix_sign() -> None:
    assert etc_zone(-7.0) == "Etc/GMT+7" and etc_zone(1.0) == "Etc/GMT-1" and etc_zone(0.0) == "Etc/GMT"
    with pytest.raises(ValueError, match="not a whole hour"):
        etc_zone(5.5)


def test_cli_reads_the_admin_token_from_the_named_variable_only(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.delenv("SOME_TOKEN_VAR", raising=False)
    args = [
        "provision",
        "--service-url",
        "http://127.0.0.1:9",
        "--name",
        "x",
        "--credentials",
        str(tmp_path / "c"),
    ]
    with pytest.raises(SystemExit) as exc:
        cli.main([*args, "--admin-token-env", "SOME_TOKEN_VAR"])
    assert exc.value.code == 2
    assert "the admin token variable SOME_TOKEN_VAR is not set" in capsys.readouterr().err
    # A service that does not answer: exit 1 with the reason, no file.
    monkeypatch.setenv("SOME_TOKEN_VAR", ADMIN)
    assert cli.main([*args, "--admin-token-env", "SOME_TOKEN_VAR", "--wait", "0"]) == 1
    assert "not ready after 0 s" in capsys.readouterr().err
    assert not (tmp_path / "c").exists()


def test_run_with_credentials_talks_to_the_service(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "credentials.json"
    with FakeService() as fake:
        save_credentials(
            path, Credentials(building_id=fake.building_id, gateway_token=fake.token, service_url=fake.url)
        )
        day = date(2017, 7, 1).isoformat()
        code = cli.main(
            ["run", "--controller", "service", "--credentials", str(path), "--out", str(tmp_path / "out"),
             "--start", day, "--end", day, "--quiet"]
        )  # fmt: skip
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["controller_counts"] == {"service-policy": 96}  # the URL came from the file
    assert len(fake.stored) == 96


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--token", "t"], "--credentials replaces --building-id and --token"),
        (["--building-id", "b"], "--credentials replaces --building-id and --token"),
        (["--controller", "baseline"], "--credentials goes with --controller service"),
    ],
)
def test_run_credentials_conflicts(
    tmp_path: Path, extra: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "c.json"
    save_credentials(path, Credentials(building_id="b1", gateway_token="t"))
    args = ["run", "--controller", "service", "--credentials", str(path), "--out", str(tmp_path), *extra]
    with pytest.raises(SystemExit) as exc:
        cli.main(args)
    assert exc.value.code == 2 and message in capsys.readouterr().err


def test_run_with_a_missing_credentials_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        cli.main(["run", "--controller", "service", "--credentials", str(tmp_path / "none.json"),
                  "--out", str(tmp_path)])  # fmt: skip
    assert exc.value.code == 2
    assert "does not exist; run 'modnn-bridge provision' first" in capsys.readouterr().err


def test_credentials_file_never_world_readable_even_with_a_loose_umask(tmp_path: Path) -> None:
    old = os.umask(0)
    try:
        save_credentials(tmp_path / "c.json", Credentials(building_id="b", gateway_token="t"))
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "c.json").stat().st_mode) == 0o600
