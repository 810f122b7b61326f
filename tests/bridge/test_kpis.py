"""compute_kpis is a pure function over readings rows: checked against hand-computed values."""

from __future__ import annotations

from datetime import date, datetime, timedelta, timezone

import pytest

from simulator_bridge.kpis import compute_kpis

TZ = timezone(timedelta(hours=-7))
STEP = timedelta(minutes=15)


def day_rows(day: date, temp, occupied, power_w=lambda start: 0.0) -> list[dict]:
    """96 rows of one day; the callables take the interval start (datetime)."""
    rows = []
    start = datetime(day.year, day.month, day.day, tzinfo=TZ)
    for k in range(96):
        s = start + k * STEP
        rows.append(
            {
                "timestamp": (s + STEP).isoformat(),
                "zone_temp_c": temp(s),
                "outdoor_temp_c": 30.0,
                "solar_w_m2": 0.0,
                "occupancy": 1.0 if occupied(s) else 0.0,
                "hvac_power_w": power_w(s),
                "supply_airflow_m3s": 0.0,
            }
        )
    return rows


def test_violation_counts_only_occupied_degrees_above_the_active_setpoint() -> None:
    # Occupied before 08:00 and from 18:00; 25 C all day: 1 K above 24 for 14 h occupied.
    rows = day_rows(date(2017, 7, 1), lambda s: 25.0, lambda s: s.hour < 8 or s.hour >= 18)
    k = compute_kpis(rows)
    assert k["occupied_violation_ch"] == pytest.approx(14.0)
    assert k["occupied_violation_ch_per_day"] == {"2017-07-01": pytest.approx(14.0)}
    assert k["total_violation_ch"] == pytest.approx(14.0)  # 25 < 32 when unoccupied
    assert k["steps"] == 96 and k["days"] == 1


def test_unoccupied_excess_over_32_counts_in_the_total_only() -> None:
    rows = day_rows(date(2017, 7, 1), lambda s: 33.0 if 12 <= s.hour < 14 else 24.0, lambda s: s.hour < 8)
    k = compute_kpis(rows)
    assert k["occupied_violation_ch"] == 0.0
    assert k["total_violation_ch"] == pytest.approx(2.0)  # 1 K for 2 h


def test_peak_window_is_intervals_starting_in_15_to_18_and_energy_in_kwh() -> None:
    def power(s: datetime) -> float:
        if s.hour == 14 and s.minute == 45:
            return -5000.0  # ends 15:00: outside the window
        if s.hour == 17 and s.minute == 45:
            return -2000.0  # ends 18:00: inside
        if s.hour == 18:
            return -9000.0  # after the window
        return -1000.0

    rows = day_rows(date(2017, 7, 1), lambda s: 24.0, lambda s: True, power)
    k = compute_kpis(rows)
    assert k["peak_cooling_kw"] == pytest.approx(2.0)
    assert k["peak_cooling_kw_daily_mean"] == pytest.approx(2.0)
    # 14:45 at 5 kW, 17:45 at 2 kW, four intervals of 18:xx at 9 kW, the other 90 at 1 kW; 0.25 h each.
    assert k["cooling_energy_kwh"] == pytest.approx((5 + 2 + 4 * 9 + 90 * 1) * 0.25)
    # Heating (positive power) is not cooling.
    warm = day_rows(date(2017, 7, 1), lambda s: 24.0, lambda s: True, lambda s: 500.0)
    assert compute_kpis(warm)["cooling_energy_kwh"] == 0.0


def test_days_filter_and_the_midnight_row_belongs_to_the_previous_day() -> None:
    rows = day_rows(date(2017, 7, 1), lambda s: 25.0, lambda s: True) + day_rows(
        date(2017, 7, 2), lambda s: 26.0, lambda s: True
    )
    assert rows[95]["timestamp"] == "2017-07-02T00:00:00-07:00"
    k = compute_kpis(rows)
    assert k["occupied_violation_ch_per_day"] == {
        "2017-07-01": pytest.approx(24.0),
        "2017-07-02": pytest.approx(48.0),
    }
    after = compute_kpis(rows, days=lambda d: d > date(2017, 7, 1))
    assert after["occupied_violation_ch"] == pytest.approx(48.0) and after["steps"] == 96
    assert compute_kpis(rows, days={date(2017, 7, 1)})["occupied_violation_ch"] == pytest.approx(24.0)
    assert after["first_timestamp"] == "2017-07-02T00:15:00-07:00"


def test_rows_from_csv_strings_and_explicit_setpoints() -> None:
    rows = [
        {k: str(v) for k, v in r.items()} for r in day_rows(date(2017, 7, 1), lambda s: 25.0, lambda s: True)
    ]
    assert compute_kpis(rows)["occupied_violation_ch"] == pytest.approx(24.0)
    assert compute_kpis(rows, setpoints=[24.5] * 96)["occupied_violation_ch"] == pytest.approx(12.0)


def test_arrival_temperature_and_recovery_time() -> None:
    # Away 08:00-18:00; the zone is 28 C until 20:00, then 24.
    rows = day_rows(
        date(2017, 7, 1),
        lambda s: 28.0 if 8 <= s.hour < 20 else 24.0,
        lambda s: s.hour < 8 or s.hour >= 18,
    )
    k = compute_kpis(rows)
    assert k["zone_temp_at_arrival_c_mean"] == pytest.approx(28.0)
    # Arrival 18:00; the first row at or below 24.25 is the one ending 20:15 (its start 20:00 has 24).
    assert k["recovery_hours_after_arrival_mean"] == pytest.approx(2.25)
    assert compute_kpis([])["steps"] == 0


def test_prediction_errors_of_the_closed_loop() -> None:
    from datetime import datetime, timedelta, timezone

    from simulator_bridge.kpis import prediction_errors

    tz = timezone(timedelta(hours=-7))
    t0 = datetime(2017, 7, 1, 0, 15, tzinfo=tz)
    step = timedelta(minutes=15)
    readings = [{"timestamp": (t0 + i * step).isoformat(), "zone_temp_c": 24.0 + 0.1 * i, "hvac_power_w": -1000.0}
                for i in range(40)]
    # Every plan predicts 0.05 degC per step less warming than happened (bias +0.05 k) and plans 1100 W.
    decisions = [{"timestamp": (t0 + i * step).isoformat(),
                  "predicted_1_zone_temp_c": 24.0 + 0.1 * i - 0.05,
                  "predicted_4_zone_temp_c": 24.0 + 0.1 * (i + 3) - 0.2,
                  "predicted_16_zone_temp_c": "",
                  "planned_power_w": -1100.0} for i in range(20)]
    e = prediction_errors(decisions, readings)
    assert e["lead_1"] == {"n": 20, "bias_c": 0.05, "mae_c": 0.05}
    assert e["lead_4"]["n"] == 20 and abs(e["lead_4"]["bias_c"] - 0.2) < 1e-9
    assert e["lead_16"] == {"n": 0, "bias_c": None, "mae_c": None}
    assert e["delivery"] == {"n": 20, "bias_w": 100.0, "mae_w": 100.0}  # 100 W less cooling than planned
    assert prediction_errors(decisions, readings, days=lambda d: False)["lead_1"]["n"] == 0
