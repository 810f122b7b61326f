"""Restart without loss: SIGKILL the real `modnn serve` in the middle of a closed-loop EnergyPlus run, start it again.

The building has a real champion beforehand (a tiny ModNN and its control law trained
in-process on the RC fake, through the same execution path a training run takes), so the
service decides by its policy before and after the restart and the new process has to
reload the champion from the database. While the service is gone the bridge decides with
its local baseline and buffers its readings; when it is back the bridge replays them.

Afterwards: the readings table holds every interval of the run exactly once with the values
the bridge measured, every step the bridge says the service decided has its stored decision
(but the one answered within the decision recorder's delay, 20 ms, before the SIGKILL, whose
record may not have been written yet: docs/reliability.md), and the registry (model versions, champion, audit log) is byte-for-byte what it was.
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import Engine, func, select
from sqlalchemy.orm import Session

from service.config import Settings
from service.domain import buildings
from service.storage.models import Decision, ModelAuditEntry, ModelVersion, Reading
from tests.conftest import ADMIN_TOKEN
from tests.procs import around_traceback
from tests.registry.conftest import TINY_TRAINING, ingest
from tests.registry.test_execution import LOOSE_GATE, run_in_process
from tests.reliability.netfault import (
    REPO,
    FaultProxy,
    free_port,
    serve_env,
    start_serve,
    stop_process,
    wait_ready,
)

START, END = "2017-07-01", "2017-07-02"  # two simulated days: 192 steps
RUN_FIRST = datetime.fromisoformat("2017-07-01T00:15:00-07:00")  # the first interval's end
STEPS = 192
KILL_AFTER_READINGS = 100  # SIGKILL once this many of the run's readings are stored
DOWN_S = 2.0  # then keep the service gone this long before starting it again
# Read at import: the settings fixtures clear every MODNN_* variable before a test runs.
FULL = bool(os.environ.get("MODNN_RELIABILITY_FULL"))


def registry_state(engine: Engine, building_id: str) -> dict[str, Any]:
    """Everything of the building's registry: versions (with artifact digests), champion, audit log."""
    with Session(engine) as s:
        versions = [
            (mv.id, mv.version, mv.kind, mv.status, mv.promoted_at, hashlib.sha256(mv.artifact).hexdigest(),
             hashlib.sha256(mv.policy_artifact or b"").hexdigest(), json.dumps(mv.gate, sort_keys=True))
            for mv in s.scalars(select(ModelVersion).where(ModelVersion.building_id == building_id).order_by(ModelVersion.id))
        ]
        audit = [
            (a.id, a.at, a.actor, a.action, a.from_version, a.to_version, a.reason)
            for a in s.scalars(select(ModelAuditEntry).where(ModelAuditEntry.building_id == building_id).order_by(ModelAuditEntry.id))
        ]
        champion = s.execute(
            select(ModelVersion.id, ModelVersion.version).where(
                ModelVersion.building_id == building_id, ModelVersion.status == "champion"
            )
        ).all()
    return {"versions": versions, "audit": audit, "champion": [tuple(c) for c in champion]}


def run_readings(engine: Engine, building_id: str) -> list[Reading]:
    with Session(engine) as s:
        return list(s.scalars(select(Reading).where(Reading.building_id == building_id, Reading.ts >= RUN_FIRST).order_by(Reading.ts)))


def count_run_readings(engine: Engine, building_id: str) -> int:
    with engine.connect() as conn:
        q = select(func.count()).select_from(Reading).where(Reading.building_id == building_id, Reading.ts >= RUN_FIRST)
        return int(conn.execute(q).scalar_one())


@pytest.fixture
def champion_building(db_url: str, session: Session, engine: Engine, rc_records: list[dict[str, Any]],
                      settings_factory: Callable[..., Settings]) -> tuple[str, str]:
    """A building with ten June days of the RC fake and a champion trained on them; (id, gateway token)."""
    if not db_url.startswith("sqlite") and not FULL:
        # CI time: the embedded default is the case where a killed process must recover the file
        # itself (WAL); the Postgres run (docs/reliability.md) is opt-in.
        pytest.skip("Postgres restart run: set MODNN_RELIABILITY_FULL=1")
    building, token = buildings.create(session, name="restart house", timezone="Etc/GMT+7")
    ingest(session, building.id, rc_records)
    run = run_in_process(engine, settings_factory(**TINY_TRAINING, **LOOSE_GATE), building.id, ["modnn"])
    assert run.status == "succeeded", run.error
    return building.id, token


def test_sigkill_restart_during_a_closed_loop_run_loses_nothing(
    db_url: str, engine: Engine, champion_building: tuple[str, str], tmp_path: Path
) -> None:
    building_id, token = champion_building
    before = registry_state(engine, building_id)
    assert len(before["champion"]) == 1 and before["audit"], before

    port = free_port()  # fixed for both service processes
    env = serve_env(db_url, ADMIN_TOKEN)
    log = tmp_path / "serve.log"
    first = start_serve(port, env, log)
    second: subprocess.Popen[bytes] | None = None
    proxy = FaultProxy(port, hold_s=0.25).start()  # the bridge's network: a dead host costs it 0.25 s a step
    out = tmp_path / "bridge"
    bridge: subprocess.Popen[bytes] | None = None
    try:
        wait_ready(f"http://127.0.0.1:{port}", first, log)
        bridge = subprocess.Popen(
            [sys.executable, "-m", "simulator_bridge.cli", "run", "--controller", "service",
             "--service-url", f"http://127.0.0.1:{proxy.port}", "--building-id", building_id, "--token", token,
             "--out", str(out), "--start", START, "--end", END, "--timeout", "2", "--quiet"],
            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        )
        deadline = time.monotonic() + 120
        while count_run_readings(engine, building_id) < KILL_AFTER_READINGS:
            assert bridge.poll() is None, bridge.communicate()[1].decode()[-2000:]
            assert time.monotonic() < deadline, "the bridge did not get going"
            time.sleep(0.02)
        first.send_signal(signal.SIGKILL)  # no shutdown handler runs: whatever was in flight is cut
        first.wait(10)
        assert first.returncode == -signal.SIGKILL
        stored_at_kill = count_run_readings(engine, building_id)
        time.sleep(DOWN_S)
        second = start_serve(port, env, log)
        restart_s = wait_ready(f"http://127.0.0.1:{port}", second, log)
        stdout, stderr = bridge.communicate(timeout=240)
        assert bridge.returncode == 0, stderr.decode()[-3000:]
    finally:
        if bridge is not None and bridge.poll() is None:
            bridge.kill()
            bridge.wait()
        proxy.stop()
        for proc in (first, second):
            if proc is not None:
                stop_process(proc)

    summary = json.loads(stdout)
    counts, service = summary["controller_counts"], summary["service"]
    # The bridge fell back while the service was gone, and the service decided again afterwards.
    assert counts.get("local-baseline", 0) >= 3, summary
    assert counts.get("service-policy", 0) > 0, summary
    assert sum(counts.values()) == STEPS
    # Every reading went out: none left in the buffer, none refused.
    assert (service["readings_unsent"], service["readings_rejected"]) == (0, 0), summary
    assert service["readings_sent"] >= STEPS

    # The readings table: every interval of the run once, with the measured values.
    rows = run_readings(engine, building_id)
    stamps = [r.ts for r in rows]
    assert len(stamps) == len(set(stamps)) == STEPS
    assert stamps == [RUN_FIRST + timedelta(minutes=15 * i) for i in range(STEPS)]
    with open(out / "readings.csv") as fh:
        measured = list(csv.DictReader(fh))
    assert len(measured) == STEPS
    for row, m in zip(rows, measured, strict=True):
        assert row.ts == datetime.fromisoformat(m["timestamp"])
        for field in ("zone_temp_c", "outdoor_temp_c", "solar_w_m2", "occupancy", "hvac_power_w", "supply_airflow_m3s"):
            assert getattr(row, field) == pytest.approx(float(m[field]), abs=1e-9), (m["timestamp"], field)

    # Each step the service decided has its stored decision (the interval that starts at it).
    with Session(engine) as s:
        decided = {d.ts: d for d in s.scalars(select(Decision).where(Decision.building_id == building_id))}
    with open(out / "decisions.csv") as fh:
        steps = list(csv.DictReader(fh))
    served = [st for st in steps if st["source"].startswith("service-")]
    # A record is written behind its answer (service.domain.recorder), batched over 20 ms: the decisions
    # answered in the last window before the SIGKILL may have lost their records. Only those: the last
    # steps the service decided, one after another, the next one decided locally (the service gone). A
    # step takes a few ms, so a window holds a few (two were seen); ten is far more than 20 ms holds.
    lost = [i for i, st in enumerate(steps)
            if st["source"].startswith("service-") and datetime.fromisoformat(st["interval_start"]) not in decided]
    if lost:
        assert lost == list(range(lost[0], lost[-1] + 1)) and len(lost) <= 10, [steps[i] for i in lost]
        assert steps[lost[-1] + 1]["source"] == "local-baseline", [steps[i] for i in lost]
    for st in served:
        d = decided.get(datetime.fromisoformat(st["interval_start"]))
        if d is None:
            continue  # the one above
        assert d.source == ("policy" if st["source"] == "service-policy" else "fallback")
        assert d.supply_airflow_m3s == pytest.approx(float(st["supply_airflow_command_m3s"]), abs=1e-9)
    policy_versions = {d.model_version for d in decided.values() if d.source == "policy"}
    assert policy_versions == {before["champion"][0][1]}

    # The registry is exactly as it was.
    assert registry_state(engine, building_id) == before

    latency = sorted(float(st["latency_ms"]) for st in served if st["latency_ms"])
    record = {
        "backend": "sqlite" if db_url.startswith("sqlite") else "postgres",
        "stored_at_kill": stored_at_kill,
        "decision_records_lost_at_kill": len(lost),
        "restart_s": round(restart_s, 2),
        "controller_counts": counts,
        "readings_sent": service["readings_sent"],
        "failed_steps_by_kind": service["failed_steps_by_kind"],
        "service_step_ms_median_max": (latency[len(latency) // 2], latency[-1]),
        "bridge_wall_s": summary["wall_time_s"],
    }
    print("restart result:", json.dumps(record))
    assert "Traceback" not in log.read_text(), around_traceback(log.read_text())
