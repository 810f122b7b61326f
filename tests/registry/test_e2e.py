"""End to end over HTTP on the EnergyPlus testbed: two weeks of readings, one training run, the gate's verdicts.

The readings come from the real testbed (``modnn-bridge run --controller baseline``, June 1-16,
seed 0: 16 days to 06-17 00:00) and are posted through the API; the reading that completes 14 days
(``first_training_days``' default) fires the data trigger in the request that brings it, and the
in-process scheduler's worker (a real child process, as in ``modnn serve`` on SQLite) trains ModNN
and the LSTM on exactly those 14 days, judged by the default gate. Training is capped by epochs
(30, and the control law 20) with no binding wall budget, so the result does not depend on how busy
the machine is.

Measured on these 14 days (30 epochs): ModNN MAE 0.415 degC, TRV+ = TRV- = 0, MMD 0.057: champion
with its control law. LSTM MAE 0.421, TRV+ = TRV- = 0, MMD 0.146: rejected on MMD. The LSTM's TRV
is 0 on these short subsets (docs/models.md: it shows on the full summer),
so the test asserts what the gate named rather than TRV.
"""

from __future__ import annotations

import csv
import subprocess
import sys
import time
import warnings
from collections.abc import Callable, Iterator
from typing import Any

import pytest
from sqlalchemy import Engine

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from fastapi.testclient import TestClient

from service.api.app import create_app
from service.config import Settings
from tests.conftest import ADMIN_TOKEN

ADMIN = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
NUMBERS = ("zone_temp_c", "outdoor_temp_c", "solar_w_m2", "occupancy", "hvac_power_w", "supply_airflow_m3s")


@pytest.fixture(scope="session")
def testbed_readings(tmp_path_factory: pytest.TempPathFactory) -> list[dict[str, Any]]:
    """Sixteen days of the EnergyPlus house under the baseline controller, as reading records."""
    out = tmp_path_factory.mktemp("testbed")
    subprocess.run(
        [sys.executable, "-m", "simulator_bridge.cli", "run", "--controller", "baseline",
         "--start", "2017-06-01", "--end", "2017-06-16", "--seed", "0", "--out", str(out)],
        check=True, capture_output=True, timeout=600,
    )
    with open(out / "readings.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    return [{"timestamp": r["timestamp"], **{k: float(r[k]) for k in NUMBERS}} for r in rows]


@pytest.fixture
def served(settings_factory: Callable[..., Settings], engine: Engine) -> Iterator[TestClient]:
    """The app with the in-process scheduler (triggers + worker), default training and gate."""
    settings = settings_factory(
        scheduler_in_process=True, worker_poll_s=0.2, first_training_days=14,
        training_max_epochs=30, training_max_seconds=600.0, policy_max_epochs=20, policy_max_seconds=600.0,
    )
    with TestClient(create_app(settings, engine=engine)) as client:
        yield client


def test_two_weeks_of_testbed_readings_train_a_modnn_champion_and_reject_the_lstm(
    served: TestClient, testbed_readings: list[dict[str, Any]]
) -> None:
    assert len(testbed_readings) == 16 * 96
    created = served.post("/v1/buildings", json={"name": "testbed", "timezone": "Etc/GMT+7"}, headers=ADMIN)
    building = created.json()
    gateway = {"Authorization": f"Bearer {building['gateway_token']}"}
    base = f"/v1/buildings/{building['id']}"

    # 14 days complete at the 1344th reading: the batch that brings it reports the run it queued,
    # which trains on exactly the first 14 days although the batch goes on for two more.
    first = served.post(f"{base}/readings", json={"readings": testbed_readings[: 14 * 96 - 1]}, headers=gateway)
    assert first.json()["training_run"] is None
    second = served.post(f"{base}/readings", json={"readings": testbed_readings[14 * 96 - 1 :]}, headers=gateway)
    run_ref = second.json()["training_run"]
    assert run_ref is not None and run_ref["status"] in ("queued", "running")
    conflict = served.post(f"{base}/training-runs", json={}, headers=ADMIN)
    assert conflict.status_code == 409 and run_ref["id"] in conflict.json()["error"]["message"]

    # Wait as the bridge does: poll the run on the building's path with the gateway token.
    stages: list[str] = []
    deadline = time.monotonic() + 600
    while True:
        run = served.get(f"{base}/training-runs/{run_ref['id']}", headers=gateway).json()
        if run["progress"] and (not stages or stages[-1] != run["progress"]["stage"]):
            stages.append(run["progress"]["stage"])
        if run["status"] in ("succeeded", "failed") or time.monotonic() > deadline:
            break
        time.sleep(0.2)
    assert run["status"] == "succeeded", run
    # The data window ends at the reading that completed the 14 days (06-15 00:00 local).
    assert run["trigger"] == "data" and run["data_end"] == "2017-06-15T07:00:00Z"
    assert run["result"]["n_readings"] == 14 * 96
    assert "training modnn" in stages and "training lstm" in stages and stages[-1] == "done", stages

    models = {m["kind"]: m for m in served.get(f"{base}/models", headers=ADMIN).json()["models"]}
    modnn, lstm = models["modnn"], models["lstm"]

    assert modnn["status"] == "champion" and modnn["has_policy"] is True
    assert modnn["metrics"]["trv_plus_ch"] == 0.0 and modnn["metrics"]["trv_minus_ch"] == 0.0
    checks = {c["name"]: c for c in modnn["gate"]["checks"]}
    assert modnn["gate"]["passed"] is True and all(c["passed"] for c in checks.values())
    assert set(checks) == {"trv_plus_ch", "trv_minus_ch", "mmd", "mae_c", "jacobian_min", "trv_probe_ch", "champion_mae"}
    assert checks["trv_plus_ch"]["value"] == 0.0 and checks["trv_plus_ch"]["threshold"] == 0.0
    assert checks["jacobian_min"]["value"] > 0 and checks["jacobian_min"]["threshold"] == 0.0
    assert checks["trv_probe_ch"]["value"] == 0.0 and checks["trv_probe_ch"]["threshold"] == 0.0
    assert checks["mmd"]["threshold"] == 0.12 and checks["mae_c"]["threshold"] == 1.0

    assert lstm["status"] == "rejected" and lstm["has_policy"] is False
    failed = [c["name"] for c in lstm["gate"]["checks"] if not c["passed"]]
    assert failed, lstm["gate"]
    assert lstm["status_reason"] == f"failed the gate: {', '.join(failed)}"
    for c in lstm["gate"]["checks"]:
        if c["name"] in ("trv_plus_ch", "trv_minus_ch", "trv_probe_ch"):
            assert c["passed"] == (c["value"] == 0.0)  # TRV fails exactly when it is not zero

    audit = served.get(f"{base}/audit", headers=ADMIN).json()["entries"]
    assert [(e["action"], e["to_version"]) for e in audit] == [("reject", lstm["version"]), ("auto_promote", modnn["version"])]
    detail = served.get(f"{base}/models/{modnn['version']}", headers=ADMIN).json()
    assert detail["policy_metrics"]["days"] >= 1 and len(detail["history"]) >= 1
