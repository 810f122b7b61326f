"""The decision's horizon inputs on the fast path equal the documented reference functions.

``decisions.persistence_weather`` and ``decisions.calendar_of`` replace, on the decision path,
``service.control.forecast.persistence_weather`` (a dict of the day's readings, one lookup per step)
and ``slot_of_interval_end`` / ``price_signal`` (one local-time conversion each per step). They must
give the same arrays: gaps in yesterday, a reading off the grid, a horizon longer than the day, and a
DST change inside the horizon.
"""

from __future__ import annotations

import datetime as dt
from types import SimpleNamespace
from zoneinfo import ZoneInfo

import numpy as np
import pytest

from service.control import forecast as fc
from service.domain import decisions
from service.domain.buildings import PeakWindow

STEP = dt.timedelta(minutes=15)


def _rows(at: dt.datetime, *, drop: set[int] = frozenset(), off_grid: bool = False) -> list[SimpleNamespace]:
    rows = []
    for i in range(96):
        if i in drop:
            continue
        ts = at - dt.timedelta(days=1) + STEP * (i + 1)
        rows.append(SimpleNamespace(ts=ts, outdoor_temp_c=20.0 + i * 0.1, solar_w_m2=float(i * 7)))
    if off_grid:
        rows.insert(10, SimpleNamespace(ts=rows[9].ts + dt.timedelta(minutes=7), outdoor_temp_c=-99.0, solar_w_m2=-99.0))
    return rows


@pytest.mark.parametrize(
    ("drop", "off_grid", "steps"),
    [(set(), False, 96), ({0, 5, 6, 50, 95}, False, 96), (set(range(40, 96)), False, 96), (set(), True, 96),
     ({3}, False, 120), (set(), False, 8)],
)
def test_persistence_weather_equals_the_reference(drop, off_grid, steps) -> None:
    at = dt.datetime(2024, 6, 15, 12, 0, tzinfo=dt.UTC)
    rows = _rows(at, drop=drop, off_grid=off_grid)
    ends = fc.horizon_timestamps(at, steps)
    want_t, want_s = fc.persistence_weather(ends, {r.ts: (r.outdoor_temp_c, r.solar_w_m2) for r in rows})
    got_t, got_s = decisions.persistence_weather(at, rows, steps)
    np.testing.assert_array_equal(got_t, want_t)
    np.testing.assert_array_equal(got_s, want_s)


def test_persistence_weather_without_rows_raises() -> None:
    with pytest.raises(ValueError):
        decisions.persistence_weather(dt.datetime(2024, 6, 15, tzinfo=dt.UTC), [], 96)


@pytest.mark.parametrize(
    ("tz", "at"),
    [("Etc/GMT+7", dt.datetime(2024, 6, 15, 12, 0, tzinfo=dt.UTC)),
     ("America/Denver", dt.datetime(2024, 3, 9, 20, 0, tzinfo=dt.UTC)),  # spring forward inside the horizon
     ("America/Denver", dt.datetime(2024, 11, 2, 20, 0, tzinfo=dt.UTC)),  # fall back inside the horizon
     ("Asia/Kolkata", dt.datetime(2024, 6, 15, 3, 45, tzinfo=dt.UTC))],
)
def test_calendar_equals_the_reference(tz, at) -> None:
    zone = ZoneInfo(tz)
    peak = PeakWindow(start=dt.time(15, 0), end=dt.time(18, 30))
    ends = fc.horizon_timestamps(at, 96)
    slots, price = decisions.calendar_of(ends, zone, peak)
    np.testing.assert_array_equal(slots, [fc.slot_of_interval_end(e, zone) for e in ends])
    np.testing.assert_array_equal(price, fc.price_signal(ends, zone, peak_start=peak.start, peak_end=peak.end))
    assert (price == 3.0).any() and (price == 1.0).any()


@pytest.mark.parametrize(("lo", "hi"), [(0.0, 0.16), (0.02, 0.16), (0.05, 0.05)])
def test_vectorised_airflow_equals_the_rule(lo, hi) -> None:
    from service.control.rules import airflow_for_power_m3s

    rng = np.random.default_rng(0)
    power = np.concatenate([-rng.uniform(0, 5000, 200), [0.0, 10.0, -0.0, np.nan, -np.inf, np.inf, -1e-9, -3000.0]])
    zone = np.concatenate([rng.uniform(5, 35, 200), [25.0, 25.0, 25.0, 25.0, 25.0, 25.0, 13.4, np.nan]])
    zone[:8] = [13.0, 13.49, 13.5, 13.51, 12.0, 40.0, 60.0, -np.inf]  # around MIN_SUPPLY_DELTA_C
    got = decisions.airflows_for_powers_m3s(power, zone, supply_temp_c=13.0, airflow_min_m3s=lo, airflow_max_m3s=hi,
                                            heat_capacity_j_m3k=1150.0)
    want = [airflow_for_power_m3s(hvac_power_w=float(p), zone_temp_c=float(z), supply_temp_c=13.0, airflow_min_m3s=lo,
                                  airflow_max_m3s=hi, heat_capacity_j_m3k=1150.0) for p, z in zip(power, zone, strict=True)]
    assert got.tolist() == want
    assert lo in want and hi in want  # the minimum and the maximum branch are exercised
    assert lo == hi or any(lo < w < hi for w in want)  # and the unclipped one
