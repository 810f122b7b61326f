import datetime as dt
from zoneinfo import ZoneInfo

import numpy as np
import pytest

from service.control import forecast as fc
from service.control.rules import airflow_for_power_m3s, baseline_on, power_for_airflow_w

TZ = ZoneInfo("Etc/GMT+7")  # UTC-7, the Denver testbed's standard time


@pytest.mark.parametrize(
    ("temp", "was_on", "expected"),
    [(24.3, False, True), (24.2, False, False), (24.2, True, True), (23.8, True, True), (23.7, True, False)],
)
def test_baseline_band(temp, was_on, expected):
    assert baseline_on(zone_temp_c=temp, setpoint_c=24.0, was_on=was_on) is expected


def test_airflow_power_round_trip_and_clipping():
    q = power_for_airflow_w(airflow_m3s=0.1, zone_temp_c=25.0, supply_temp_c=13.0)
    assert q == pytest.approx(-1.2 * 1005 * 0.1 * 12)
    back = airflow_for_power_m3s(hvac_power_w=q, zone_temp_c=25.0, supply_temp_c=13.0, airflow_min_m3s=0, airflow_max_m3s=0.16)
    assert back == pytest.approx(0.1)
    # more than the limit -> clipped; heating request or a zone colder than supply -> minimum
    assert airflow_for_power_m3s(hvac_power_w=-1e6, zone_temp_c=25, supply_temp_c=13, airflow_min_m3s=0, airflow_max_m3s=0.16) == 0.16
    assert airflow_for_power_m3s(hvac_power_w=500, zone_temp_c=25, supply_temp_c=13, airflow_min_m3s=0, airflow_max_m3s=0.16) == 0
    assert airflow_for_power_m3s(hvac_power_w=-500, zone_temp_c=13.2, supply_temp_c=13, airflow_min_m3s=0, airflow_max_m3s=0.16) == 0
    assert airflow_for_power_m3s(hvac_power_w=float("nan"), zone_temp_c=25, supply_temp_c=13, airflow_min_m3s=0, airflow_max_m3s=0.16) == 0


def test_slots_follow_interval_start_in_local_time():
    # the interval ending 00:15 local starts at 00:00 -> slot 0; ending 00:00 -> slot 95 of the day before
    assert fc.slot_of_interval_end(dt.datetime(2017, 6, 1, 7, 15, tzinfo=dt.UTC), TZ) == 0
    assert fc.slot_of_interval_end(dt.datetime(2017, 6, 1, 7, 0, tzinfo=dt.UTC), TZ) == 95


def test_typical_day_and_conservative_mask():
    slots = np.tile(np.arange(96), 10)
    occ = np.zeros(960)
    occ[(slots >= 64) | (slots < 32)] = 1.0  # home 16:00-08:00 every day
    occ[np.arange(960) // 96 == 0] = 1.0  # one day at home all day: 10 % < threshold
    prob = fc.typical_day_occupancy(slots, occ)
    assert prob[64] == 1.0 and prob[40] == pytest.approx(0.1)
    mask = fc.occupied_mask(prob, np.arange(96))
    assert mask[64] and mask[62] and mask[63] and not mask[61]  # two steps of lead before arrival
    assert not mask[40]
    unseen = np.full(96, np.nan)
    assert fc.occupied_mask(unseen, np.arange(96)).all()  # no data: assume someone is home
    upper = fc.comfort_upper_c(mask, occupied_upper_c=24, unoccupied_upper_c=32)
    assert upper[64] == 24 and upper[40] == 32


def test_price_peak_window_uses_interval_start():
    at = dt.datetime(2017, 6, 1, 14, 45, tzinfo=TZ)
    ends = fc.horizon_timestamps(at, 96)
    slots, price = fc.horizon_calendar(ends, TZ, peak_start=dt.time(15), peak_end=dt.time(18))
    assert slots.tolist() == [fc.slot_of_interval_end(e, TZ) for e in ends]
    assert price[0] == 1.0  # 14:45-15:00
    assert price[1] == 3.0  # 15:00-15:15
    assert price[12] == 3.0 and price[13] == 1.0  # 17:45-18:00 peak, 18:00-18:15 not
    assert int((price == 3.0).sum()) == 12


def test_persistence_weather_uses_yesterday_then_latest():
    at = dt.datetime(2017, 6, 2, 0, 0, tzinfo=TZ)
    from types import SimpleNamespace

    history = [SimpleNamespace(ts=at - dt.timedelta(minutes=15 * i), outdoor_temp_c=20.0 + i, solar_w_m2=100.0 * i)
               for i in reversed(range(0, 50))]  # oldest first, as the decision reads them
    temp, solar = fc.persistence_weather(at, history, 96)
    # step 96 ends at at + 24 h: yesterday's value is the reading at `at` (i=0)
    assert temp[95] == 20.0
    # step 1 ends at at+15 min: yesterday is at-23h45 = i=95, missing -> latest (i=0)
    assert temp[0] == 20.0
    # step 50 ends at at + 12h30: yesterday at - 11h30 = i=46
    assert temp[49] == 20.0 + 46 and solar[49] == 4600.0
    with pytest.raises(ValueError):
        fc.persistence_weather(at, [], 96)


def test_air_heat_capacity_estimate_recovers_the_conversion_and_refuses_too_little_data():
    import numpy as np

    from service.control.rules import estimate_air_heat_capacity

    rng = np.random.default_rng(0)
    n = 400
    temp = 24 + rng.normal(0, 2, n)
    flow = np.where(rng.random(n) < 0.5, 0.16, 0.0)
    power = np.zeros(n)
    power[1:] = -990.0 * flow[1:] * (temp[:-1] - 13.0)  # the interval's power from the temperature at its start
    k = estimate_air_heat_capacity(temp, flow, power, supply_temp_c=13.0)
    assert k is not None and abs(k - 990.0) < 1e-6
    # sea-level conversion differs by ~18 %: the estimate is what turns a planned power into airflow
    assert abs(k - 1.2 * 1005) > 200
    assert estimate_air_heat_capacity(temp[:10], flow[:10], power[:10], supply_temp_c=13.0) is None
    assert estimate_air_heat_capacity(temp, np.zeros(n), power * 0, supply_temp_c=13.0) is None
    assert estimate_air_heat_capacity(temp, flow, power * 3, supply_temp_c=13.0) is None  # implausible air


def test_airflow_conversion_uses_the_given_heat_capacity():
    q = power_for_airflow_w(airflow_m3s=0.1, zone_temp_c=25.0, supply_temp_c=13.0, heat_capacity_j_m3k=990.0)
    assert q == pytest.approx(-990.0 * 0.1 * 12.0)
    back = airflow_for_power_m3s(hvac_power_w=q, zone_temp_c=25.0, supply_temp_c=13.0, airflow_min_m3s=0,
                                 airflow_max_m3s=0.16, heat_capacity_j_m3k=990.0)
    assert back == pytest.approx(0.1)
