"""Two ``modnn scheduler`` processes on one database: one trigger, exactly one training run executed.

Both processes run the data-trigger job every 0.3 s and a worker that polls every 0.1 s, so
both see the trigger and both try to claim; the partial unique index lets one run be queued
and the claim lets one worker execute it. Run on Postgres (the multi-replica setup, SKIP
LOCKED) and on SQLite (two processes on one file, the conditional UPDATE). Both stop cleanly
on SIGTERM.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from sqlalchemy import Engine, select
from sqlalchemy.orm import Session

from service.storage.models import ModelVersion, TrainingRun
from tests.conftest import ADMIN_TOKEN
from tests.registry.conftest import TINY_TRAINING, ingest, new_building
from tests.registry.test_execution import LOOSE_GATE

REPO = Path(__file__).resolve().parents[2]


def scheduler_env(db_url: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MODNN_")}
    settings = {**TINY_TRAINING, **LOOSE_GATE, "first_training_days": 10, "training_kinds": "modnn",
                "trigger_poll_s": 0.3, "worker_poll_s": 0.1, "lease_s": 5.0}
    for key, value in settings.items():
        env[f"MODNN_{key.upper()}"] = json.dumps(value) if isinstance(value, dict) else str(value)
    env.update(MODNN_DATABASE_URL=db_url, MODNN_ADMIN_TOKEN=ADMIN_TOKEN, MODNN_ENV="production")
    return env


def start(db_url: str, log: Path) -> tuple[subprocess.Popen[bytes], object]:
    fh = open(log, "wb")  # noqa: SIM115  (closed by the test)
    proc = subprocess.Popen([sys.executable, "-m", "service.cli", "scheduler", "--log-level", "info"],
                            cwd=REPO, env=scheduler_env(db_url), stdout=fh, stderr=subprocess.STDOUT)
    return proc, fh


def test_two_scheduler_processes_execute_one_run(db_url: str, engine: Engine, session: Session, rc_records,
                                                 tmp_path: Path) -> None:
    b = new_building(session)
    procs = [start(db_url, tmp_path / f"scheduler-{i}.log") for i in range(2)]
    try:
        time.sleep(4.0)  # both up and polling (imports, migration check)
        for proc, _ in procs:
            assert proc.poll() is None, (tmp_path / "scheduler-0.log").read_text()
        ingest(session, b.id, rc_records)  # the trigger: 10 days of readings complete first_training_days = 10
        deadline = time.monotonic() + 180
        runs: list[TrainingRun] = []
        while time.monotonic() < deadline:
            session.rollback()
            runs = list(session.scalars(select(TrainingRun)))
            if runs and all(r.status in ("succeeded", "failed") for r in runs):
                break
            time.sleep(0.3)
        time.sleep(2.0)  # several more trigger and claim rounds in both processes: nothing new may start
    finally:
        for proc, _ in procs:
            proc.send_signal(signal.SIGTERM)
        codes = [proc.wait(timeout=30) for proc, _ in procs]
        for _, fh in procs:
            fh.close()  # type: ignore[attr-defined]
    logs = [(tmp_path / f"scheduler-{i}.log").read_text() for i in range(2)]
    session.rollback()
    runs = list(session.scalars(select(TrainingRun)))
    assert len(runs) == 1, logs
    run = runs[0]
    assert (run.trigger, run.status, run.attempt) == ("data", "succeeded", 1), (run.error, logs)
    versions = list(session.scalars(select(ModelVersion)))
    assert [(v.version, v.kind, v.status) for v in versions] == [(1, "modnn", "champion")]
    executing = [line for log in logs for line in log.splitlines() if f"executing run {run.id}" in line]
    assert len(executing) == 1, logs
    assert codes == [0, 0], logs
    assert all("modnn scheduler: stopped" in log for log in logs), logs
