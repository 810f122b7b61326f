"""Fixtures of the browser tests: a real ``modnn serve`` with a trained champion, and headless Chromium.

The service is a subprocess on a free port with a temporary SQLite database and small
training settings. It gets two weeks of EnergyPlus testbed readings (simulated once per
session with the bridge's baseline controller), one training run (ModNN and the LSTM
challenger), and a day of served decisions, so every chart of the dashboard has data.

The browser is Debian's Chromium at /usr/bin/chromium driven by playwright; playwright's
own browser download is never used. Without /usr/bin/chromium the browser tests are skipped
and say why (playwright itself is a dev dependency, so its absence is an error).
"""

from __future__ import annotations

import csv
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.procs import ServeProcess, service_env

REPO = Path(__file__).resolve().parents[2]
CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
SCREENSHOTS = REPO / "out" / "screenshots"  # test artefacts; the README's copies live in docs/screenshots
ADMIN_TOKEN = "dashboard-test-admin-token-0123456789"
TESTBED_START, TESTBED_END = "2017-06-01", "2017-06-16"  # two weeks (and two days) of the Denver summer
TRAINING_TIMEOUT_S = 900.0

# Small training for a test: a few epochs under a wall budget. The MMD bound is looser than the
# production default (0.12): a two-week model measures about 0.12-0.13 (README, training-time table),
# and the test needs a champion, not the paper's numbers.
TRAINING_ENV = {
    "MODNN_TRAINING_KINDS": "modnn,lstm",
    "MODNN_TRAINING_MAX_EPOCHS": "12",
    "MODNN_TRAINING_MAX_SECONDS": "15",
    "MODNN_POLICY_MAX_EPOCHS": "5",
    "MODNN_POLICY_MAX_SECONDS": "10",
    "MODNN_GATE_MMD_MAX": "0.3",
    "MODNN_GATE_MAE_MAX_C": "1.5",
    "MODNN_WORKER_POLL_S": "0.2",
}


@dataclass(frozen=True)
class LiveService:
    """A running service with one building that has a trained champion."""

    base_url: str
    admin_token: str
    building_id: str
    building_name: str
    champion_version: int
    versions: list[dict[str, Any]]
    log: Path
    database_url: str  # the service's SQLite file (a test adds a row beside the service)

    @property
    def headers(self) -> dict[str, str]:
        """Admin authorization headers."""
        return {"Authorization": f"Bearer {self.admin_token}"}

    def url(self, path: str) -> str:
        """Return the absolute URL of ``path``."""
        return f"{self.base_url}{path}"


@pytest.fixture(scope="session")
def chromium_path() -> Path:
    """Debian's Chromium; skip (with the reason) when it is missing. playwright is a dev dependency: no skip."""
    if not CHROMIUM.exists():
        pytest.skip(
            f"{CHROMIUM} is missing: install Debian's chromium and chromium-driver (apt-get) "
            "to run the dashboard browser tests (.ci/run does)"
        )
    return CHROMIUM


@pytest.fixture(scope="session")
def testbed_readings(tmp_path_factory: pytest.TempPathFactory) -> list[dict[str, Any]]:
    """Two weeks of EnergyPlus testbed readings (baseline controller), simulated once per session."""
    out = tmp_path_factory.mktemp("testbed")
    subprocess.run(
        [
            sys.executable,
            "-m",
            "simulator_bridge.cli",
            "run",
            "--controller",
            "baseline",
            "--start",
            TESTBED_START,
            "--end",
            TESTBED_END,
            "--seed",
            "0",
            "--out",
            str(out),
            "--quiet",
        ],
        cwd=REPO,
        check=True,
        capture_output=True,
        timeout=600,
    )
    with (out / "readings.csv").open(newline="") as f:
        return [
            {k: (v if k == "timestamp" else float(v)) for k, v in row.items()} for row in csv.DictReader(f)
        ]


def _wait_for_run(http: httpx.Client, run_id: str, log: Path) -> dict[str, Any]:
    deadline = time.monotonic() + TRAINING_TIMEOUT_S
    while time.monotonic() < deadline:
        run = http.get(f"/v1/training-runs/{run_id}").json()
        if run["status"] in ("succeeded", "failed"):
            return run  # type: ignore[no-any-return]
        time.sleep(1.0)
    raise AssertionError(
        f"training run {run_id} did not finish in {TRAINING_TIMEOUT_S} s:\n{log.read_text()[-4000:]}"
    )


def _get_retrying(http: httpx.Client, path: str, **kwargs: Any) -> httpx.Response:
    """GET, retrying a 503 as its contract says (SQLite answers "database is locked" while the
    in-process training worker writes)."""
    for _ in range(10):
        r = http.get(path, **kwargs)
        if r.status_code != 503:
            return r
        time.sleep(
            float(r.headers.get("Retry-After", "0.5")) if r.headers.get("Retry-After", "").isdigit() else 0.5
        )
    return r


@pytest.fixture(scope="session")
def live_service(
    chromium_path: Path, testbed_readings: list[dict[str, Any]], tmp_path_factory: pytest.TempPathFactory
) -> Iterator[LiveService]:
    """A real ``modnn serve`` (temp SQLite) with a building, its readings, a champion and served decisions."""
    tmp = tmp_path_factory.mktemp("live")
    database_url = f"sqlite:///{tmp / 'dashboard.db'}"
    env = service_env(
        database_url,
        ADMIN_TOKEN,
        MODNN_ENV="development",
        MODNN_SCHEDULER_IN_PROCESS="true",
        **TRAINING_ENV,
    )
    log = tmp / "serve.log"
    # With the access log (log level info): a test checks the token never shows up in it.
    server = ServeProcess(env, log, log_level="info", access_log=True, ready_path="/readyz")
    base = server.base
    try:
        server.start()
        headers = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
        with httpx.Client(base_url=base, headers=headers, timeout=60.0) as http:
            name = "Denver test house"
            created = http.post("/v1/buildings", json={"name": name, "timezone": "Etc/GMT+7"})
            assert created.status_code == 201, created.text
            building_id = created.json()["id"]
            run_id = None
            for i in range(0, len(testbed_readings), 1000):
                r = http.post(
                    f"/v1/buildings/{building_id}/readings", json={"readings": testbed_readings[i : i + 1000]}
                )
                assert r.status_code == 200, r.text
                run_id = run_id or (r.json().get("training_run") or {}).get("id")
            if run_id is None:  # the data trigger (two weeks of readings) did not queue one: ask
                queued = http.post(f"/v1/buildings/{building_id}/training-runs", json={})
                assert queued.status_code == 202, queued.text
                run_id = queued.json()["id"]
            run = _wait_for_run(http, run_id, log)
            assert run["status"] == "succeeded", f"training failed: {run}\n{log.read_text()[-4000:]}"
            models = http.get(f"/v1/buildings/{building_id}/models").json()
            versions = models["models"]
            champions = [m for m in versions if m["status"] == "champion"]
            assert champions, f"no champion after training: {versions}"
            # A day of decisions at the end of the data, so the decision series has points.
            last = datetime.fromisoformat(testbed_readings[-1]["timestamp"])
            # The last one is a fallback: the reading ending at its start has not arrived.
            for k in range(95, -2, -1):
                at = last - timedelta(minutes=15 * k)
                d = _get_retrying(
                    http, f"/v1/buildings/{building_id}/decision", params={"at": at.isoformat()}
                )
                assert d.status_code == 200, d.text
        yield LiveService(
            base_url=base,
            admin_token=ADMIN_TOKEN,
            building_id=building_id,
            building_name=name,
            champion_version=champions[0]["version"],
            versions=versions,
            log=log,
            database_url=database_url,
        )
    finally:
        server.stop(timeout_s=20)


@pytest.fixture(scope="session")
def browser(chromium_path: Path) -> Iterator[Any]:
    """Headless Debian Chromium under playwright (never playwright's own download)."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(chromium_path), args=CHROMIUM_ARGS)
        yield b
        b.close()


@pytest.fixture(scope="session")
def screenshots() -> Path:
    """Directory for the page screenshots (test artefacts)."""
    if SCREENSHOTS.exists():
        shutil.rmtree(SCREENSHOTS)
    SCREENSHOTS.mkdir(parents=True)
    return SCREENSHOTS
