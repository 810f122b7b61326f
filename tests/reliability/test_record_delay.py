"""MODNN_DECISION_RECORD_DELAY_MS=0: each decision's record is written before its answer leaves.

With the default (20 ms) a SIGKILL right after an answer may lose its record
(test_restart.py allows exactly that); with 0 nothing is lost. A real ``modnn serve`` is killed
the moment the answer has arrived, and the record is in the database.
"""

from __future__ import annotations

import signal
from datetime import datetime, timedelta

import httpx
import pytest
from sqlalchemy import Engine, select
from sqlalchemy.orm import Session

from service.storage.models import Decision
from tests.conftest import ADMIN_TOKEN, T0, readings_series
from tests.procs import ServeProcess, service_env


@pytest.mark.parametrize("delay_ms", ["0", "10000"])
def test_with_no_delay_a_record_survives_a_kill_right_after_its_answer(  # type: ignore[no-untyped-def]
    db_url: str, engine: Engine, tmp_path, delay_ms: str
) -> None:
    """With 0 every answered decision is stored; with a window longer than the test (the control),
    the kill loses them all: what the setting buys."""
    env = service_env(db_url, ADMIN_TOKEN, MODNN_DECISION_RECORD_DELAY_MS=delay_ms, MODNN_SCHEDULER_IN_PROCESS="false",
                      MODNN_FIRST_TRAINING_DAYS="3650")
    server = ServeProcess(env, tmp_path / "serve.log").start()
    try:
        admin = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
        with httpx.Client(base_url=server.base, timeout=30) as http:
            b = http.post("/v1/buildings", json={"name": "kill", "timezone": "Etc/GMT+7"}, headers=admin).json()
            gateway = {"Authorization": f"Bearer {b['gateway_token']}"}
            rows = readings_series(8, start=T0 + timedelta(minutes=15))
            assert http.post(f"/v1/buildings/{b['id']}/readings", json={"readings": rows}, headers=gateway).status_code == 200
            answered = []
            for k in range(5):
                at = T0 + timedelta(hours=2, minutes=15 * k)
                r = http.get(f"/v1/buildings/{b['id']}/decision", params={"at": at.isoformat()}, headers=gateway)
                assert r.status_code == 200, r.text
                answered.append(datetime.fromisoformat(r.json()["timestamp"]))
        assert server.proc is not None
        server.proc.send_signal(signal.SIGKILL)  # at once: no shutdown handler writes anything
        server.proc.wait(10)
    finally:
        server.stop()
    with Session(engine) as s:
        stored = s.scalars(select(Decision.ts).where(Decision.building_id == b["id"]).order_by(Decision.ts)).all()
    assert stored == (answered if delay_ms == "0" else [])
