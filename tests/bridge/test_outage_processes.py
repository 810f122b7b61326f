"""A real `modnn serve` SIGKILLed under a real bridge closed loop: nothing the bridge measured is lost.

Without a proxy in between a dead service answers "connection refused" at once, so the
faster-than-real-time bridge decides the rest of the run locally in well under a second and
reaches its final flush while the service is still starting again. The final flush retries
with backoff (`--flush-timeout`), and what it still cannot send goes to
`<out>/unsent_readings.jsonl` for `modnn-bridge replay` (exit 3).
"""

from __future__ import annotations

import csv
import json
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from gateway.spool import Spool
from tests.conftest import ADMIN_TOKEN
from tests.procs import REPO, ServeProcess, free_port, service_env

START, END = "2017-07-01", "2017-07-03"  # three simulated days
STEPS = 3 * 96
KILL_AFTER_READINGS = 60  # SIGKILL once this many readings are stored (a few seconds into the run)


def _env(db: Path) -> dict[str, str]:
    # No training (its CPU would only slow the loop down), no rate limit (the bridge is faster than real time).
    return service_env(f"sqlite:///{db}", ADMIN_TOKEN, MODNN_FIRST_TRAINING_DAYS="3650", MODNN_RETRAIN_CRON="off",
                       MODNN_RATE_LIMIT_PER_S="0", MODNN_SCHEDULER_IN_PROCESS="false")


def _create_building(base: str) -> tuple[str, str]:
    r = httpx.post(f"{base}/v1/buildings", json={"name": "outage house", "timezone": "Etc/GMT+7"},
                   headers={"Authorization": f"Bearer {ADMIN_TOKEN}"}, timeout=30)
    assert r.status_code == 201, r.text
    return r.json()["id"], r.json()["gateway_token"]


def _stored(db: Path, building_id: str) -> tuple[int, int]:
    """(rows, distinct timestamps) of the building's readings, read from the SQLite file itself."""
    with sqlite3.connect(db, timeout=10) as conn:
        row = conn.execute("SELECT count(*), count(DISTINCT ts) FROM readings WHERE building_id = ?",
                           (building_id,)).fetchone()
    return int(row[0]), int(row[1])


def _service_timestamps(base: str, building_id: str, token: str) -> list[str]:
    r = httpx.get(f"{base}/v1/buildings/{building_id}/readings", params={"limit": 1000},
                  headers={"Authorization": f"Bearer {token}"}, timeout=30)
    assert r.status_code == 200, r.text
    return [row["timestamp"] for row in r.json()["readings"]]


def _csv_rows(out: Path) -> list[dict[str, str]]:
    with open(out / "readings.csv") as fh:
        return list(csv.DictReader(fh))


def _utc(ts: str) -> str:
    from datetime import UTC, datetime

    return datetime.fromisoformat(ts.replace("Z", "+00:00")).astimezone(UTC).isoformat()


def _start_bridge(base: str, building_id: str, token: str, out: Path, *extra: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-m", "simulator_bridge.cli", "run", "--controller", "service", "--service-url", base,
         "--building-id", building_id, "--token", token, "--out", str(out), "--start", START, "--end", END,
         "--timeout", "1.0", "--quiet", *extra],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )


def _kill_when_stored(api: ServeProcess, db: Path, building_id: str, bridge: subprocess.Popen[bytes]) -> int:
    """SIGKILL the service once KILL_AFTER_READINGS readings are stored; return how many were."""
    deadline = time.monotonic() + 120
    while _stored(db, building_id)[0] < KILL_AFTER_READINGS:
        assert bridge.poll() is None, bridge.communicate()[1].decode()[-3000:]
        assert time.monotonic() < deadline, "the bridge did not get going"
        time.sleep(0.02)
    assert api.proc is not None
    api.proc.send_signal(signal.SIGKILL)  # no shutdown handler runs
    api.proc.wait(10)
    return _stored(db, building_id)[0]


def _stop(bridge: subprocess.Popen[bytes] | None, *apis: ServeProcess | None) -> None:
    if bridge is not None and bridge.poll() is None:
        bridge.kill()
        bridge.wait()
    for api in apis:
        if api is not None:
            api.stop()


def test_a_service_restarted_half_a_second_after_a_sigkill_gets_every_reading_once(tmp_path: Path) -> None:
    db, out, log = tmp_path / "modnn.db", tmp_path / "bridge", tmp_path / "serve.log"
    port = free_port()  # the same for both service processes
    first = ServeProcess(_env(db), log, port=port).start()
    second: ServeProcess | None = None
    bridge: subprocess.Popen[bytes] | None = None
    try:
        building_id, token = _create_building(first.base)
        bridge = _start_bridge(first.base, building_id, token, out)  # --flush-timeout: the default 60 s
        stored_at_kill = _kill_when_stored(first, db, building_id, bridge)
        killed_at = time.monotonic()
        time.sleep(0.5)
        second = ServeProcess(_env(db), log, port=port).start()
        back_after_s = time.monotonic() - killed_at
        stdout, stderr = bridge.communicate(timeout=120)
        assert bridge.returncode == 0, stderr.decode()[-3000:]
        service_timestamps = _service_timestamps(second.base, building_id, token)
    finally:
        _stop(bridge, first, second)

    # Every reading of the run stored exactly once (the primary key is (building, ts); count both anyway).
    assert _stored(db, building_id) == (STEPS, STEPS)
    summary = json.loads(stdout)
    service = summary["service"]
    assert stored_at_kill < STEPS and back_after_s > 0.5
    # The outage reached the end of the run: the bridge decided the rest locally and its final
    # flush had to wait for the new process.
    assert summary["controller_counts"].get("local-baseline", 0) > 0, summary
    assert service["final_flush_attempts"] >= 2, (service, stderr.decode()[-3000:])
    assert (service["readings_unsent"], service["readings_spooled"], service["readings_rejected"]) == (0, 0, 0)
    assert not (out / "unsent_readings.jsonl").exists()
    measured = [_utc(r["timestamp"]) for r in _csv_rows(out)]
    assert len(measured) == STEPS and [_utc(t) for t in service_timestamps] == measured
    print(f"restart: {stored_at_kill} stored at the kill, answering again {back_after_s:.1f} s later, "
          f"final flush attempts {service['final_flush_attempts']}, bridge wall {summary['wall_time_s']} s")


def test_a_service_that_stays_away_leaves_a_spool_that_replay_delivers(tmp_path: Path) -> None:
    db, out, log = tmp_path / "modnn.db", tmp_path / "bridge", tmp_path / "serve.log"
    first = ServeProcess(_env(db), log).start()
    second: ServeProcess | None = None
    bridge: subprocess.Popen[bytes] | None = None
    try:
        building_id, token = _create_building(first.base)
        bridge = _start_bridge(first.base, building_id, token, out, "--flush-timeout", "1.5")
        stored_at_kill = _kill_when_stored(first, db, building_id, bridge)
        stdout, stderr = bridge.communicate(timeout=120)
        err = stderr.decode()
        assert bridge.returncode == 3, err[-3000:]

        spool_path = out / "unsent_readings.jsonl"
        entries = Spool(spool_path).read()
        rows = _csv_rows(out)
        unsent = len(entries)
        # A batch committed just before the kill whose answer never arrived is spooled too (and is
        # harmless to send again), so the spool may start a little before the first unstored reading.
        first_unsent = [r["timestamp"] for r in rows].index(entries[0].reading["timestamp"])
        assert stored_at_kill - 10 <= first_unsent <= stored_at_kill
        assert f"{unsent} readings were not sent to the service; spooled to {spool_path}" in err, err[-3000:]
        assert "modnn-bridge replay --spool" in err and token not in err  # the hint never shows the token
        summary = json.loads(stdout)["service"]
        assert (summary["readings_unsent"], summary["readings_spooled"]) == (unsent, unsent)
        # The spool: the run's last `unsent` readings, oldest first, with the values the bridge measured.
        assert {e.building_id for e in entries} == {building_id}
        assert [e.reading["timestamp"] for e in entries] == [r["timestamp"] for r in rows[first_unsent:]]
        for entry, row in zip(entries, rows[first_unsent:], strict=True):
            assert entry.reading["zone_temp_c"] == pytest.approx(float(row["zone_temp_c"]), abs=1e-4)

        replay = [sys.executable, "-m", "simulator_bridge.cli", "replay", "--spool", str(spool_path),
                  "--building-id", building_id, "--token", token, "--timeout", "2"]
        # Still nobody there: replay keeps every line and says so.
        down = subprocess.run([*replay, "--service-url", first.base, "--flush-timeout", "0.3"],
                              cwd=REPO, capture_output=True, timeout=60)
        assert down.returncode == 3, down.stderr.decode()[-3000:]
        assert [e.line for e in Spool(spool_path).read()] == [e.line for e in entries]

        second = ServeProcess(_env(db), log).start()  # the same file, another port
        up = subprocess.run([*replay, "--service-url", second.base], cwd=REPO, capture_output=True, timeout=120)
        assert up.returncode == 0, up.stderr.decode()[-3000:]
        result = json.loads(up.stdout)
        assert (result["taken"], result["delivered"], result["unsent"]) == (unsent, unsent, 0), result
        assert not spool_path.exists()
        assert _stored(db, building_id) == (STEPS, STEPS)
        stamps = _service_timestamps(second.base, building_id, token)
        assert [_utc(t) for t in stamps] == [_utc(r["timestamp"]) for r in rows]
        # Replaying again is harmless: nothing left to send.
        again = subprocess.run([*replay, "--service-url", second.base], cwd=REPO, capture_output=True, timeout=60)
        assert again.returncode == 0 and json.loads(again.stdout)["taken"] == 0, again.stderr.decode()
    finally:
        _stop(bridge, first, second)
