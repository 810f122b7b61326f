"""The gateway's TOML file, unit conversions, REAL decoding, the wall clock's averaging and `check`."""

from __future__ import annotations

import math
import struct
from datetime import datetime, timedelta
from pathlib import Path

import pytest

from gateway import cli
from gateway.bacnet import real_value
from gateway.config import SERVICE_RANGES, ConfigError, load
from gateway.house import simulated_house_toml
from gateway.runner import WallClock
from service.domain.readings import READING_RANGES
from tests.bridge.fake_service import FakeService

from .harness import TZ, GatewayThread, House, free_udp_port

pytestmark = pytest.mark.timeout(120)


def _toml(tmp: Path, text: str | None = None, **kw: object) -> Path:
    path = tmp / "gw.toml"
    path.write_text(text if text is not None else simulated_house_toml(
        device_address="127.0.0.1:47808", gateway_address="127.0.0.2:47809", service_url="http://127.0.0.1:8000",
        building_id="b1", **kw))  # type: ignore[arg-type]
    return path


ENV = {"MODNN_GATEWAY_TOKEN": "t"}


def test_the_gateways_ranges_are_the_services() -> None:
    assert {k: v for k, v in SERVICE_RANGES.items() if k in READING_RANGES} == READING_RANGES


def test_the_simulated_house_file_loads(tmp_path: Path) -> None:
    cfg = load(_toml(tmp_path), environ=ENV)
    assert cfg.clock_source == "device" and cfg.priority == 10 and cfg.on_fallback == "relinquish"
    assert [p.object_id for p in cfg.readings.values()] == [
        "analog-input,1", "analog-input,2", "analog-input,3", "binary-input,1", "analog-input,4", "analog-input,5"]
    assert cfg.readings["zone_temp_c"].sample == "last" and cfg.readings["outdoor_temp_c"].sample == "mean"
    assert cfg.spool == tmp_path / "gateway_unsent_readings.jsonl"  # relative to the file
    assert cfg.token == "t" and cfg.commands["supply_airflow_m3s"].high == 0.16


@pytest.mark.parametrize(("edit", "message"), [
    (lambda t: t.replace('[readings.solar_w_m2]\nobject = "analog-input,3"\nunits = "watts-per-square-meter"\n', ""),
     "missing: solar_w_m2"),
    (lambda t: t.replace('units = "watts"', 'units = "degrees-celsius"'),
     "readings.hvac_power_w.units: degrees-celsius is a temperature, hvac_power_w is a power"),
    (lambda t: t.replace('object = "binary-input,1"', 'object = "binary-input,1"\nunits = "percent"'),
     "a binary object has no units"),
    (lambda t: t.replace("priority = 10", "priority = 17"), "not a BACnet priority within 1..16"),
    (lambda t: t.replace('[readings.zone_temp_c]\nobject', '[readings.zone_temp_c]\nobjekt = "x"\nobject'),
     "unknown key(s) objekt"),
    (lambda t: t.replace('object = "analog-output,1"', 'object = "analog-input,7"'), "commandable analog-output"),
    (lambda t: t.replace('units = "cubic-meters-per-second"\nmax', 'units = "cubic-feet-per-hour"\nmax'),
     "'cubic-feet-per-hour' is not one of"),
])
def test_a_wrong_file_says_which_key_and_why(tmp_path: Path, edit, message: str) -> None:
    base = _toml(tmp_path).read_text()
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)").replace(".", r"\.")):
        load(_toml(tmp_path, edit(base)), environ=ENV)


def test_the_token_comes_from_the_environment_or_the_credentials_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="MODNN_GATEWAY_TOKEN is not set"):
        load(_toml(tmp_path), environ={})
    (tmp_path / "creds.json").write_text('{"building_id": "b9", "gateway_token": "tok", "timezone": "Etc/GMT+5", '
                                         '"service_url": "http://127.0.0.1:8123"}')
    text = simulated_house_toml(device_address="127.0.0.1:1", gateway_address="127.0.0.2:2",
                                credentials="creds.json")
    cfg = load(_toml(tmp_path, text.replace('timezone = "Etc/GMT+7"\n', "")), environ={})
    assert (cfg.building_id, cfg.token, cfg.service_url, str(cfg.timezone)) == (
        "b9", "tok", "http://127.0.0.1:8123", "Etc/GMT+5")


def test_units_convert_both_ways(tmp_path: Path) -> None:
    text = _toml(tmp_path).read_text()
    text = text.replace('[readings.outdoor_temp_c]\nobject = "analog-input,2"\nunits = "degrees-celsius"',
                        '[readings.outdoor_temp_c]\nobject = "analog-input,2"\nunits = "degrees-fahrenheit"')
    text = text.replace('units = "watts"', 'units = "kilowatts"\nscale = -1.0')  # a cooling power the BMS shows positive
    text = text.replace('object = "analog-output,1"\nunits = "cubic-meters-per-second"\nmax = 0.16',
                        'object = "analog-output,1"\nunits = "cubic-feet-per-minute"')
    cfg = load(_toml(tmp_path, text), environ=ENV)
    assert cfg.readings["outdoor_temp_c"].to_service(95.0) == pytest.approx(35.0)
    assert cfg.readings["hvac_power_w"].to_service(1.5) == pytest.approx(-1500.0)
    airflow = cfg.commands["supply_airflow_m3s"]
    assert airflow.from_service(0.16) == pytest.approx(339.02, abs=0.01)
    assert airflow.to_service(airflow.from_service(0.08)) == pytest.approx(0.08)


def test_real_values_come_back_as_the_decimals_written() -> None:
    for x in (0.16, 24.1234, -1234.56, 0.15999, 845.23, 31.825, 0.0, 1e-5):
        f32 = struct.unpack("<f", struct.pack("<f", x))[0]  # what a REAL carries
        assert real_value(f32) == x, (x, f32)
    assert math.isnan(real_value(math.nan))


def test_the_wall_clock_averages_the_intervals_samples(tmp_path: Path) -> None:
    """Sampled every 60 s (fake time): the mean over the interval, the zone temperature at its end."""
    house = House()
    start = datetime(2017, 7, 1, 0, 10, 30, tzinfo=TZ)  # mid-interval: the first reading lacks samples
    now = [start.timestamp()]
    faults = {(0, 30): {3, 4}, (0, 45): set(range(1, 11))}  # solar faulty at these minutes of those intervals

    def minute_of(ts: float) -> tuple[datetime, int]:
        t = datetime.fromtimestamp(ts, TZ)
        end = WallClock(TZ).next_boundary(t - timedelta(seconds=1))
        return end, round((t - (end - timedelta(minutes=15))).total_seconds() / 60)

    def set_values() -> None:
        from bacpypes3.basetypes import Reliability

        end, minute = minute_of(now[0])
        d = house.device
        d.obj(("analog-input", 1)).presentValue = 24.0 + minute / 100  # zone: the end's value counts
        d.obj(("analog-input", 2)).presentValue = 20.0 + minute  # outdoor: 21 .. 35 -> mean 28
        d.obj(("analog-input", 3)).presentValue = 100.0 * minute
        for inst in (4, 5):
            d.obj(("analog-input", inst)).presentValue = 0.0
        for key in (*(("analog-input", i) for i in range(1, 6)), ("binary-input", 1)):
            faulty = key == ("analog-input", 3) and minute in faults.get((end.hour, end.minute), ())
            d.obj(key).reliability = Reliability("noSensor" if faulty else "noFaultDetected")  # -> status-flags

    async def sleep(seconds: float) -> None:
        now[0] += seconds
        house.device.call(set_values)

    house.device.call(set_values)
    toml = simulated_house_toml(device_address=house.address, gateway_address=f"127.0.0.2:{free_udp_port('127.0.0.2')}",
                                building_id="b1", clock="wall", spool=str(tmp_path / "spool.jsonl"))
    try:
        with FakeService() as svc:
            path = _toml(tmp_path, toml.replace('[service]\n', f'[service]\nurl = "{svc.url}"\n'))
            cfg = load(path, environ={"MODNN_GATEWAY_TOKEN": "gw-token"})
            gw = GatewayThread(cfg, clock=WallClock(TZ, now=lambda: now[0], sleep=sleep))
            with gw:
                import time

                deadline = time.monotonic() + 60
                while len(svc.decision_requests) < 4:
                    assert time.monotonic() < deadline, svc.decision_requests
                    time.sleep(0.02)
    finally:
        house.close()
    ends = [datetime(2017, 7, 1, 0, m, tzinfo=TZ).isoformat() for m in (15, 30, 45)] + [
        datetime(2017, 7, 1, 1, 0, tzinfo=TZ).isoformat()]
    assert svc.decision_requests[:4] == ends
    assert ends[0] not in svc.readings  # 5 of 15 samples: started mid-interval
    r = svc.readings[ends[1]]
    assert r["outdoor_temp_c"] == pytest.approx(28.0) and r["zone_temp_c"] == pytest.approx(24.15)
    assert r["solar_w_m2"] == pytest.approx(100.0 * (sum(range(1, 16)) - 3 - 4) / 13)  # the 13 valid samples
    assert ends[2] not in svc.readings  # 5 of 15 solar samples valid
    assert ends[3] in svc.readings


def test_check_reads_every_point_once(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    house = House()
    house.set_points()
    try:
        path = _toml(tmp_path, simulated_house_toml(
            device_address=house.address, gateway_address=f"127.0.0.2:{free_udp_port('127.0.0.2')}",
            service_url="http://127.0.0.1:9", building_id="b1"))
        import os

        os.environ["MODNN_GATEWAY_TOKEN"] = "t"
        try:
            rc = cli.main(["check", "--config", str(path), "--log-level", "error"])
            out = capsys.readouterr().out
            assert rc == 0, out
            assert "10 of 10 points ok" in out
            assert "readings.outdoor_temp_c" in out and "degrees-celsius" in out and "31.25" in out
            assert "commands.supply_airflow_m3s" in out and "priority 10: null" in out
            wrong = path.read_text().replace('units = "watts"', 'units = "kilowatts"')
            path.write_text(wrong)
            rc = cli.main(["check", "--config", str(path), "--log-level", "error"])
            out = capsys.readouterr().out
            assert rc == 1 and "UNITS: configured kilowatts" in out, out
        finally:
            del os.environ["MODNN_GATEWAY_TOKEN"]
    finally:
        house.close()
