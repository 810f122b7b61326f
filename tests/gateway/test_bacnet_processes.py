"""The BACnet path on real processes: `modnn serve`, `modnn-bridge run --controller bacnet`, `modnn-gateway run`.

- two simulated days of the Denver house through BACnet store the same 192 readings as an HTTP
  bridge run (`--controller service`) driven by the same commands (no champion: the service's
  fallback, which this gateway writes with on_fallback = "write"): airflow and setpoint at priority 10;
- the service stopped for 2 simulated hours (the device holds its simulation while the test
  stops and restarts `modnn serve`): the gateway relinquishes at the lease's end, the device's
  baseline controls, the spooled readings arrive in order afterwards, none lost;
- the device restarted: the gateway finds it again by itself.
"""

from __future__ import annotations

import csv
import json
import os
import re
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx
import pytest

from gateway.house import simulated_house_toml
from simulator_bridge.controllers import on_off
from tests.conftest import ADMIN_TOKEN
from tests.procs import REPO, ServeProcess, free_port, service_env

from .harness import Probe, free_udp_port

pytestmark = pytest.mark.timeout(300)
PRIORITY = 10


def _env(db: Path) -> dict[str, str]:
    # No training and no rate limit: the simulated house is faster than real time.
    return service_env(f"sqlite:///{db}", ADMIN_TOKEN, MODNN_FIRST_TRAINING_DAYS="3650", MODNN_RETRAIN_CRON="off",
                       MODNN_RATE_LIMIT_PER_S="0", MODNN_SCHEDULER_IN_PROCESS="false")


def _create_building(base: str, name: str) -> tuple[str, str]:
    r = httpx.post(f"{base}/v1/buildings", json={"name": name, "timezone": "Etc/GMT+7"},
                   headers={"Authorization": f"Bearer {ADMIN_TOKEN}"}, timeout=30)
    assert r.status_code == 201, r.text
    return r.json()["id"], r.json()["gateway_token"]


def _stored(base: str, building_id: str, token: str) -> list[dict[str, Any]]:
    r = httpx.get(f"{base}/v1/buildings/{building_id}/readings", params={"limit": 1000},
                  headers={"Authorization": f"Bearer {token}"}, timeout=30)
    assert r.status_code == 200, r.text
    return r.json()["readings"]


def _csv(path: Path) -> list[dict[str, str]]:
    with open(path) as fh:
        return list(csv.DictReader(fh))


def _utc(ts: str) -> str:
    from datetime import UTC, datetime

    return datetime.fromisoformat(ts.replace("Z", "+00:00")).astimezone(UTC).isoformat()


class House:
    """A BACnet house: the bridge device and its gateway as two processes."""

    def __init__(self, tmp: Path, name: str, base: str, building_id: str, token: str, **toml: Any) -> None:
        self.dir = tmp / name
        self.dir.mkdir()
        self.device_address = f"127.0.0.1:{free_udp_port('127.0.0.1')}"
        self.config = self.dir / "gateway.toml"
        self.config.write_text(simulated_house_toml(
            device_address=self.device_address, gateway_address=f"127.0.0.2:{free_udp_port('127.0.0.2')}",
            service_url=base, building_id=building_id, priority=PRIORITY, spool="spool.jsonl",
            record="record.csv", **toml))
        self.token = token
        self.gateway: subprocess.Popen[bytes] | None = None
        self.devices: list[subprocess.Popen[bytes]] = []

    def start_gateway(self) -> None:
        env = {k: v for k, v in os.environ.items() if not k.startswith("MODNN_")} | {"MODNN_GATEWAY_TOKEN": self.token}
        with open(self.dir / "gateway.log", "ab") as log:
            self.gateway = subprocess.Popen(
                [sys.executable, "-m", "gateway.cli", "run", "--config", str(self.config),
                 "--stats", str(self.dir / "stats.json")],
                cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT)

    def start_device(self, start: str, end: str, out: str = "out", *extra: str) -> subprocess.Popen[bytes]:
        with open(self.dir / f"{out}.log", "ab") as log:
            proc = subprocess.Popen(
                [sys.executable, "-m", "simulator_bridge.cli", "run", "--controller", "bacnet", "--bacnet-address",
                 self.device_address, "--out", str(self.dir / out), "--start", start, "--end", end, "--quiet",
                 "--bacnet-step-timeout", "20", *extra],
                cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
        self.devices.append(proc)
        return proc

    def wait_device(self, proc: subprocess.Popen[bytes], timeout_s: float = 180) -> None:
        rc = proc.wait(timeout_s)
        assert rc == 0, self.logs()

    def stop_gateway(self) -> dict[str, Any]:
        assert self.gateway is not None
        if self.gateway.poll() is None:
            self.gateway.send_signal(signal.SIGTERM)
        rc = self.gateway.wait(30)
        assert rc == 0, self.logs()
        return json.loads((self.dir / "stats.json").read_text())

    def gateway_log(self) -> str:
        return (self.dir / "gateway.log").read_text(errors="replace")

    def logs(self) -> str:
        return "\n".join(f"--- {p.name}\n{p.read_text(errors='replace')[-4000:]}" for p in sorted(self.dir.glob("*.log")))

    def record(self) -> dict[str, dict[str, str]]:
        return {r["timestamp"]: r for r in _csv(self.dir / "record.csv")}

    def kill_all(self) -> None:
        for proc in [*self.devices, *([self.gateway] if self.gateway else [])]:
            if proc.poll() is None:
                proc.kill()
                proc.wait()


@pytest.fixture(scope="module")
def serve(tmp_path_factory: pytest.TempPathFactory):
    """One `modnn serve` for the module (each test has its own building); a test may stop and start it."""
    tmp = tmp_path_factory.mktemp("serve")
    api = ServeProcess(_env(tmp / "modnn.db"), tmp / "serve.log", port=free_port()).start()
    api.db = tmp / "modnn.db"  # type: ignore[attr-defined]
    try:
        yield api
    finally:
        api.stop()


def test_two_days_through_bacnet_store_the_readings_of_the_http_bridge(tmp_path: Path, serve: ServeProcess) -> None:
    bacnet_id, bacnet_token = _create_building(serve.base, "bacnet house")
    http_id, http_token = _create_building(serve.base, "http house")
    house = House(tmp_path, "bacnet", serve.base, bacnet_id, bacnet_token, on_fallback="write")
    http: subprocess.Popen[bytes] | None = None
    t0 = time.monotonic()
    try:
        house.start_gateway()
        device = house.start_device("2017-07-01", "2017-07-02")
        # The HTTP bridge beside it (another building): the same house, seed and days.
        http = subprocess.Popen(
            [sys.executable, "-m", "simulator_bridge.cli", "run", "--controller", "service", "--service-url",
             serve.base, "--building-id", http_id, "--token", http_token, "--out", str(tmp_path / "http"),
             "--start", "2017-07-01", "--end", "2017-07-02", "--timeout", "5", "--quiet"],
            cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        house.wait_device(device)
        bacnet_wall = time.monotonic() - t0
        stats = house.stop_gateway()
        _, err = http.communicate(timeout=180)
        assert http.returncode == 0, err.decode()[-3000:]
    finally:
        house.kill_all()
        if http is not None and http.poll() is None:
            http.kill()
            http.wait()

    via_bacnet = _stored(serve.base, bacnet_id, bacnet_token)
    via_http = _stored(serve.base, http_id, http_token)
    assert len(via_bacnet) == len(via_http) == 192
    fields = [k for k in via_http[0] if k != "timestamp"]
    exact = 0
    for a, b in zip(via_bacnet, via_http, strict=True):
        assert a["timestamp"] == b["timestamp"]
        for f in fields:
            assert a[f] == pytest.approx(b[f], abs=1e-9), (a["timestamp"], f, a[f], b[f])
            exact += a[f] == b[f]
    # What the device measured is what the service stored.
    device_rows = _csv(tmp_path / "bacnet" / "out" / "readings.csv")
    assert [_utc(r["timestamp"]) for r in device_rows] == [_utc(r["timestamp"]) for r in via_bacnet]
    for row, stored in zip(device_rows, via_bacnet, strict=True):
        assert all(float(row[f]) == pytest.approx(stored[f], abs=1e-9) for f in fields), (row, stored)
    # The same commands: the service's (fallback) decisions, written at priority 10 and applied.
    bacnet_steps = _csv(tmp_path / "bacnet" / "out" / "decisions.csv")
    http_steps = _csv(tmp_path / "http" / "decisions.csv")
    assert len(bacnet_steps) == len(http_steps) == 192
    assert {r["source"] for r in bacnet_steps} == {"bacnet-command"}
    assert all(r["reason"].startswith(f"bacnet priority {PRIORITY};") for r in bacnet_steps)
    assert {r["source"] for r in http_steps} == {"service-fallback"}
    assert [float(r["supply_airflow_command_m3s"]) for r in bacnet_steps] == [
        float(r["supply_airflow_command_m3s"]) for r in http_steps]
    assert any(float(r["supply_airflow_command_m3s"]) > 0 for r in bacnet_steps)  # it did cool
    # The cooling setpoint too: the fallback's, written at the same priority (the device says which slot holds it).
    setpoints = [re.fullmatch(rf"bacnet priority {PRIORITY}; setpoint (\S+) C at priority (\d+)", r["reason"])
                 for r in bacnet_steps]
    assert all(setpoints), [r["reason"] for r, m in zip(bacnet_steps, setpoints, strict=True) if not m][:3]
    assert {int(m.group(2)) for m in setpoints if m} == {PRIORITY}
    assert [float(r["setpoint_c"]) for r in bacnet_steps] == [float(r["setpoint_c"]) for r in http_steps]
    assert [float(m.group(1)) for m in setpoints if m] == [float(r["setpoint_c"]) for r in http_steps]
    kpis = json.loads((tmp_path / "bacnet" / "out" / "kpis.json").read_text())
    assert kpis["bacnet"]["airflow_priority_counts"] == {f"priority-{PRIORITY}": 192}
    assert kpis["bacnet"]["step_timeouts"] == 0 and kpis["bacnet"]["acknowledged"] == 193
    # The gateway: 192 readings posted; the run's first interval had none (nothing had ended yet).
    assert stats["readings_posted"] == 192 and stats["readings_rejected_points"] == 1, stats
    assert stats["readings_rejected_service"] == 0 and stats["readings_waiting_in_spool"] == 0, stats
    print(f"\nBACnet 2 days: wall {bacnet_wall:.1f} s (device process, beside the HTTP bridge); "
          f"{exact} of {192 * len(fields)} values bit-identical; gateway per interval median "
          f"{stats['cost_ms_median']} ms, p99 {stats['cost_ms_p99']} ms")


def test_the_service_stopped_for_two_simulated_hours(tmp_path: Path, serve: ServeProcess) -> None:
    building_id, token = _create_building(serve.base, "outage house")
    house = House(tmp_path, "bacnet", serve.base, building_id, token, on_fallback="write")
    probe = Probe(house.device_address)
    stop_at, back_at = "2017-07-01T12:00", "2017-07-01T14:00"
    try:
        house.start_gateway()
        device = house.start_device("2017-07-01", "2017-07-01", "out", "--bacnet-pause-at", stop_at,
                                    "--bacnet-pause-at", back_at)
        # Held before 12:00 (the gateway has handled 11:45): stop the service, let 2 simulated hours pass.
        assert probe.wait_held(alive=lambda: device.poll() is None).startswith("2017-07-01T11:45")
        serve.stop()
        probe.release()
        assert probe.wait_held(alive=lambda: device.poll() is None).startswith("2017-07-01T13:45")
        serve.start()  # the same port and database
        probe.release()
        house.wait_device(device)
        stats = house.stop_gateway()
    finally:
        probe.close()
        house.kill_all()
        if serve.proc is None or serve.proc.poll() is not None:
            serve.start()
    stored = _stored(serve.base, building_id, token)
    db = serve.db  # type: ignore[attr-defined]

    steps = {r["interval_start"]: r for r in _csv(house.dir / "out" / "decisions.csv")}
    outage = [f"2017-07-01T{h:02d}:{m:02d}:00-07:00" for h in (12, 13) for m in (0, 15, 30, 45)]
    for start, row in steps.items():
        if start in outage:
            # Relinquished at the lease's end (the 11:45 decision was valid until 12:00): the device's
            # own on-off baseline ran these eight intervals.
            assert row["source"] == "local-baseline", row
        else:
            assert row["source"] == "bacnet-command" and row["reason"].startswith(f"bacnet priority {PRIORITY};"), row
    previous = float(steps["2017-07-01T11:45:00-07:00"]["supply_airflow_command_m3s"])
    for start in outage:  # and the baseline is the on-off rule at the schedule's setpoint
        row = steps[start]
        on = on_off(float(row["zone_temp_start_c"]), float(row["setpoint_c"]), 0.25, previous > 0)
        assert float(row["supply_airflow_command_m3s"]) == (0.16 if on else 0.0), row
        previous = float(row["supply_airflow_command_m3s"])
    record = house.record()
    assert [record[s]["action"] for s in outage] == ["relinquish"] * 8
    assert {record[s]["decision"] for s in outage} == {"error:connect"}
    assert record["2017-07-01T11:45:00-07:00"]["action"] == "write"
    assert record["2017-07-01T14:00:00-07:00"]["action"] == "write"
    assert [record[s]["reading"] for s in outage] == ["buffered"] * 8
    log_text = house.gateway_log()
    assert "relinquished priority 10 at 2017-07-01T12:00:00-07:00" in log_text, log_text[-3000:]
    assert "lease ended 2017-07-01T12:00:00-07:00" in log_text
    assert ("delivered 9 buffered readings in order (2017-07-01T12:00:00-07:00 .. 2017-07-01T14:00:00-07:00)"
            in log_text), log_text[-3000:]
    # None lost: every reading the device measured is stored, once, with its values.
    device_rows = _csv(house.dir / "out" / "readings.csv")
    assert len(stored) == len(device_rows) == 96
    assert [_utc(r["timestamp"]) for r in device_rows] == [_utc(r["timestamp"]) for r in stored]
    assert stats["readings_posted"] == 96 and stats["readings_waiting_in_spool"] == 0, stats
    assert not (house.dir / "spool.jsonl").exists()
    # In order: the backlog went in one batch, oldest first (SQLite's rowid is the insertion order).
    with sqlite3.connect(db) as conn:
        rows = conn.execute("SELECT ts FROM readings WHERE building_id = ? ORDER BY rowid", (building_id,)).fetchall()
    assert [r[0] for r in rows] == sorted(r[0] for r in rows)


def test_the_gateway_finds_a_restarted_device_by_itself(tmp_path: Path, serve: ServeProcess) -> None:
    building_id, token = _create_building(serve.base, "restart house")
    house = House(tmp_path, "bacnet", serve.base, building_id, token, on_fallback="write")
    probe = Probe(house.device_address)
    try:
        house.start_gateway()
        first = house.start_device("2017-07-01", "2017-07-01", "first", "--bacnet-pause-at", "2017-07-01T06:00")
        assert probe.wait_held(alive=lambda: first.poll() is None).startswith("2017-07-01T05:45")
        first.send_signal(signal.SIGKILL)  # the device dies: no goodbye
        first.wait(10)
        deadline = time.monotonic() + 30
        while "is not answering" not in house.gateway_log():
            assert time.monotonic() < deadline, house.logs()
            time.sleep(0.1)
        second = house.start_device("2017-07-02", "2017-07-02", "second")  # the same address
        house.wait_device(second)
        stats = house.stop_gateway()
    finally:
        probe.close()
        house.kill_all()
    log_text = house.gateway_log()
    assert "device house" in log_text and "answers again after" in log_text, log_text[-3000:]
    steps = _csv(house.dir / "second" / "decisions.csv")
    assert len(steps) == 96 and {r["source"] for r in steps} == {"bacnet-command"}, {r["source"] for r in steps}
    stored = [_utc(r["timestamp"]) for r in _stored(serve.base, building_id, token)]
    # The first device published the readings ending 00:15 .. 05:45 (held before 06:00, then killed);
    # the second one its whole day.
    first = [_utc(f"2017-07-01T{h:02d}:{m:02d}:00-07:00") for h in range(6) for m in (0, 15, 30, 45)][1:]
    second = [_utc(r["timestamp"]) for r in _csv(house.dir / "second" / "readings.csv")]
    assert stored == first + second, stored[:30]
    assert stats["readings_waiting_in_spool"] == 0, stats
