"""The gateway against the house's BACnet device (no EnergyPlus) and the fake service, in one process.

Points that error, report fault or read out of range; the service's fallback; the lease; the
spool when the service is away. Each test drives a few intervals by hand (a second or two).
"""

from __future__ import annotations

import csv
import logging
import math
from datetime import datetime
from pathlib import Path

import pytest

from gateway.spool import Spool
from simulator_bridge.bacnet_device import BacnetDevice
from tests.bridge.fake_service import Behaviour, FakeService, airflow_for

from .harness import STEP, T0, GatewayThread, House, config, intervals, reading_for

pytestmark = pytest.mark.timeout(120)


def _records(path: Path) -> dict[str, dict[str, str]]:
    with open(path) as fh:
        return {row["timestamp"]: row for row in csv.DictReader(fh)}


def test_a_point_that_errors_or_reads_out_of_range_rejects_its_interval_and_nothing_is_made_up(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    ts = intervals(8)
    faults = {
        ts[2].isoformat(): "range",  # outdoor 75 C
        ts[3].isoformat(): "fault",  # solar reports fault (its sensor)
        ts[4].isoformat(): "gone",  # hvac power object deleted: unknown-object
        ts[5].isoformat(): "nan",  # zone temperature NaN
    }
    removed: list[object] = []

    def inject(t_iso: str, device: BacnetDevice) -> None:
        from bacpypes3.basetypes import Reliability, StatusFlags

        if removed:  # the deleted object is back for the following intervals
            device.app.add_object(removed.pop())
        kind = faults.get(t_iso)
        if kind == "fault":
            solar = device.obj(("analog-input", 3))
            solar.statusFlags = StatusFlags([0, 1, 0, 0])
            solar.reliability = Reliability("noSensor")
        elif kind == "gone":
            power = device.obj(("analog-input", 4))
            device.app.delete_object(power)
            removed.append(power)

    house = House(on_publish=inject)
    readings = {t.isoformat(): reading_for(t) for t in ts}
    readings[ts[2].isoformat()]["outdoor_temp_c"] = 75.0
    readings[ts[5].isoformat()]["zone_temp_c"] = math.nan
    caplog.set_level(logging.WARNING, logger="gateway")
    try:
        with FakeService() as svc, GatewayThread(config(tmp_path, house, svc.url)):
            house.step(T0, None)  # the run's first interval: no reading yet (the points report fault)
            for t in ts:
                house.step(t, readings[t.isoformat()])
    finally:
        house.close()

    bad = set(faults)
    good = [t.isoformat() for t in ts if t.isoformat() not in bad]
    # Only the whole readings reached the service, each once, with exactly the device's values.
    assert sorted(svc.stored) == sorted(good) and set(svc.stored.values()) == {1}
    for t in good:
        assert svc.readings[t] == readings[t], t
    # Every interval still asked for its decision and got its commands at priority 10.
    assert svc.decision_requests == [T0.isoformat(), *(t.isoformat() for t in ts)]
    for t in [T0, *ts]:
        decision = house.decisions[t.isoformat()]
        assert decision.source == "bacnet-command" and decision.reason.startswith("bacnet priority 10;")
        assert decision.supply_airflow_m3s == airflow_for(t)
    # One clear line per rejected interval, naming the point and why.
    lines = [r.getMessage() for r in caplog.records if "not posted" in r.getMessage()]
    assert len(lines) == 1 + len(bad), lines
    by_t = {t: next(line for line in lines if t in line) for t in bad}
    assert "readings.outdoor_temp_c (house analog-input,2 present-value)" in by_t[ts[2].isoformat()]
    assert "outside the plausible range [-60, 60]" in by_t[ts[2].isoformat()]
    assert "readings.solar_w_m2" in by_t[ts[3].isoformat()] and "status fault, reliability no-sensor" in by_t[ts[3].isoformat()]
    assert "readings.hvac_power_w" in by_t[ts[4].isoformat()] and "unknown-object" in by_t[ts[4].isoformat()]
    assert "readings.zone_temp_c" in by_t[ts[5].isoformat()] and "nan" in by_t[ts[5].isoformat()]
    for t in bad:  # only the faulty point is named
        assert by_t[t].count("readings.") == 1, by_t[t]
    record = _records(tmp_path / "record.csv")
    assert {t for t, r in record.items() if r["reading"] == "rejected"} == bad | {T0.isoformat()}


def test_the_fallback_relinquishes_and_the_device_baseline_acts(tmp_path: Path) -> None:
    house = House()
    start = datetime(2017, 7, 1, 0, 0, tzinfo=T0.tzinfo)
    ts = intervals(12, start)  # 00:15 .. 03:00; the fake service answers its fallback at hour 1
    try:
        with FakeService(behaviour=Behaviour(fallback_hours={1})) as svc, \
                GatewayThread(config(tmp_path, house, svc.url)):
            for t in ts:
                house.step(t, reading_for(t), zone_temp_c=26.0)  # warm: the baseline cools at full flow
    finally:
        house.close()
    for t in ts:
        d = house.decisions[t.isoformat()]
        if t.hour == 1:
            assert d.source == "local-baseline" and d.supply_airflow_m3s == 0.16, (t, d)
            assert d.reason == "relinquish default: on-off baseline at 24 C", d.reason
        else:
            assert (d.source, d.supply_airflow_m3s) == ("bacnet-command", airflow_for(t)), (t, d)
    record = _records(tmp_path / "record.csv")
    assert {t for t, r in record.items() if r["action"] == "relinquish"} == {
        t.isoformat() for t in ts if t.hour == 1}
    assert all(r["decision"] == ("fallback" if r["action"] == "relinquish" else "policy") for r in record.values())


def test_on_fallback_write_applies_the_services_fallback(tmp_path: Path) -> None:
    house = House()
    ts = intervals(6, datetime(2017, 7, 1, 0, 30, tzinfo=T0.tzinfo))  # 00:45 .. 02:00
    try:
        with FakeService(behaviour=Behaviour(fallback_hours={1})) as svc, \
                GatewayThread(config(tmp_path, house, svc.url, on_fallback="write")):
            for t in ts:
                house.step(t, reading_for(t), zone_temp_c=23.0)  # cool: the baseline would stay off
    finally:
        house.close()
    for t in ts:
        d = house.decisions[t.isoformat()]
        expected = 0.16 if t.hour == 1 else airflow_for(t)  # the fake fallback's 0.16, at our priority
        assert (d.source, d.supply_airflow_m3s) == ("bacnet-command", expected), (t, d)
        assert d.reason == "bacnet priority 10; setpoint 24 C at priority 10", d.reason


def test_the_service_away_relinquishes_at_the_lease_end_and_the_spool_replays_in_order(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    house = House()
    ts = intervals(16)  # 00:15 .. 04:00; the service is down 01:00 .. 02:00
    down_from, down_until = T0 + 4 * STEP, T0 + 8 * STEP
    caplog.set_level(logging.WARNING, logger="gateway")
    behaviour = Behaviour(down_from=down_from, down_until=down_until)
    try:
        with FakeService(behaviour=behaviour) as svc, GatewayThread(config(tmp_path, house, svc.url)):
            for t in ts:
                house.step(t, reading_for(t), zone_temp_c=26.0)
                if t == down_from + 2 * STEP:
                    spool = Spool(tmp_path / "spool.jsonl").read()
                    assert [e.reading["timestamp"] for e in spool] == [
                        (down_from + k * STEP).isoformat() for k in range(3)]
    finally:
        house.close()
    down = {(down_from + k * STEP).isoformat() for k in range(4)}
    for t in ts:
        d = house.decisions[t.isoformat()]
        # The lease of the decision before the outage ended at down_from: relinquished right there.
        assert d.source == ("local-baseline" if t.isoformat() in down else "bacnet-command"), (t, d)
    assert sorted(svc.stored) == [t.isoformat() for t in ts] and set(svc.stored.values()) == {1}
    assert not (tmp_path / "spool.jsonl").exists()
    messages = [r.getMessage() for r in caplog.records]
    assert any(f"relinquished priority 10 at {down_from.isoformat()}" in m and
               f"lease ended {down_from.isoformat()}" in m for m in messages), messages
    assert any(f"delivered 5 buffered readings in order ({down_from.isoformat()} .. {down_until.isoformat()})"
               in m for m in messages), messages


class _StubLink:
    """ServiceLink stand-in: programmed decision bodies per interval (no HTTP)."""

    def __init__(self, bodies: dict[str, object]) -> None:
        self.bodies = bodies
        self.stats = None

    def waiting(self) -> int:
        return 0

    def step(self, reading, at):
        from gateway.client import ServiceError

        body = self.bodies.get(at.isoformat())
        return "posted", body if body is not None else ServiceError("connect", "refused")

    def close(self) -> None:
        pass


def test_a_longer_lease_holds_the_commands_until_it_ends(tmp_path: Path) -> None:
    house = House()
    ts = intervals(8)
    lease_end = T0 + 4 * STEP
    bodies = {ts[0].isoformat(): {"source": "policy", "supply_airflow_m3s": 0.05, "setpoint_c": 25.0,
                                  "valid_until": lease_end.isoformat(), "reason": "a one-hour decision"}}
    try:
        with GatewayThread(config(tmp_path, house, "http://127.0.0.1:9"), link=_StubLink(bodies)):
            for t in ts:
                house.step(t, reading_for(t), zone_temp_c=26.0)
    finally:
        house.close()
    for t in ts:
        d = house.decisions[t.isoformat()]
        if t < lease_end:
            assert (d.source, d.supply_airflow_m3s, d.setpoint_c) == ("bacnet-command", 0.05, 25.0), (t, d)
        else:
            assert d.source == "local-baseline", (t, d)
    record = _records(tmp_path / "record.csv")
    assert [record[t.isoformat()]["action"] for t in ts] == ["write", "hold", "hold", "relinquish", "relinquish",
                                                             "relinquish", "relinquish", "relinquish"]


def test_a_point_whose_units_are_not_the_configured_ones_is_never_used(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    house = House()
    ts = intervals(3)
    caplog.set_level(logging.ERROR, logger="gateway")
    cfg_path = tmp_path / "gateway.toml"
    try:
        with FakeService() as svc:
            config(tmp_path, house, svc.url)  # writes gateway.toml, edited below
            text = cfg_path.read_text()
            text = text.replace('object = "analog-output,1"\nunits = "cubic-meters-per-second"\nmax = 0.16',
                                'object = "analog-output,1"\nunits = "liters-per-second"')
            text = text.replace('[readings.hvac_power_w]\nobject = "analog-input,4"\nunits = "watts"',
                                '[readings.hvac_power_w]\nobject = "analog-input,4"\nunits = "kilowatts"')
            cfg_path.write_text(text)
            from gateway.config import load

            with GatewayThread(load(cfg_path, environ={"MODNN_GATEWAY_TOKEN": "gw-token"})):
                for t in ts:
                    house.step(t, reading_for(t), zone_temp_c=26.0)
    finally:
        house.close()
    assert svc.stored == {}, "no reading posted with a point in the wrong units"
    for t in ts:  # the airflow never written (the baseline runs it); the setpoint still commanded
        d = house.decisions[t.isoformat()]
        assert d.source == "local-baseline" and d.reason.endswith("setpoint 24 C at priority 10"), d
    errors = [r.getMessage() for r in caplog.records]
    assert any("commands.supply_airflow_m3s" in m and "the device says cubic-meters-per-second, the "
               "configuration liters-per-second" in m for m in errors), errors
    assert any("readings.hvac_power_w" in m and "the device says watts" in m for m in errors), errors
