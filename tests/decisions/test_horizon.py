"""The decision's horizon inputs equal the plain per-step statement of their rules.

``service.control.forecast.persistence_weather`` (one pass over the day's readings) and
``horizon_calendar`` (one local-time conversion per step for slot and price), and
``service.control.rules.airflows_for_powers_m3s`` (every plan step at once), are checked against
the obvious per-step versions written out here as oracles: a dict of yesterday's readings with one
lookup per step, one conversion per step for each of slot and price, and the scalar airflow rule.
They must give the same arrays: gaps in yesterday, a reading off the grid, a horizon longer than
the day, a DST change inside the horizon, and every branch of the airflow rule.
"""

from __future__ import annotations

import datetime as dt
import math
from types import SimpleNamespace
from zoneinfo import ZoneInfo

import numpy as np
import pytest

from service.control import forecast as fc
from service.control import rules
from service.domain.buildings import PeakWindow

STEP = dt.timedelta(minutes=15)


def _persistence_oracle(ends, history):
    """Step k takes the reading 24 h before its end, else the latest reading (dict lookup per step)."""
    latest = history[max(history)]
    temp, solar = np.empty(len(ends)), np.empty(len(ends))
    for i, end in enumerate(ends):
        temp[i], solar[i] = history.get(end - dt.timedelta(days=1), latest)
    return temp, solar


def _price_oracle(ends, tz, peak_start, peak_end):
    return np.array([3.0 if peak_start <= (e - STEP).astimezone(tz).time() < peak_end else 1.0 for e in ends])


def _airflow_oracle(p, z, supply, lo, hi, k):
    """The scalar rule as first written (rules.airflow_for_power_m3s before it was vectorised)."""
    delta = z - supply
    if not (math.isfinite(p) and math.isfinite(delta)) or p >= 0 or delta < rules.MIN_SUPPLY_DELTA_C:
        return lo
    return min(max(-p / (k * delta), lo), hi)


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
    want_t, want_s = _persistence_oracle(ends, {r.ts: (r.outdoor_temp_c, r.solar_w_m2) for r in rows})
    got_t, got_s = fc.persistence_weather(at, rows, steps)
    np.testing.assert_array_equal(got_t, want_t)
    np.testing.assert_array_equal(got_s, want_s)


def test_persistence_weather_without_rows_raises() -> None:
    with pytest.raises(ValueError):
        fc.persistence_weather(dt.datetime(2024, 6, 15, tzinfo=dt.UTC), [], 96)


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
    slots, price = fc.horizon_calendar(ends, zone, peak_start=peak.start, peak_end=peak.end)
    np.testing.assert_array_equal(slots, [fc.slot_of_interval_end(e, zone) for e in ends])
    np.testing.assert_array_equal(price, _price_oracle(ends, zone, peak.start, peak.end))
    assert (price == 3.0).any() and (price == 1.0).any()


@pytest.mark.parametrize(("lo", "hi"), [(0.0, 0.16), (0.02, 0.16), (0.05, 0.05)])
def test_vectorised_airflow_equals_the_rule(lo, hi) -> None:
    rng = np.random.default_rng(0)
    power = np.concatenate([-rng.uniform(0, 5000, 200), [0.0, 10.0, -0.0, np.nan, -np.inf, np.inf, -1e-9, -3000.0]])
    zone = np.concatenate([rng.uniform(5, 35, 200), [25.0, 25.0, 25.0, 25.0, 25.0, 25.0, 13.4, np.nan]])
    zone[:8] = [13.0, 13.49, 13.5, 13.51, 12.0, 40.0, 60.0, -np.inf]  # around MIN_SUPPLY_DELTA_C
    got = rules.airflows_for_powers_m3s(power, zone, supply_temp_c=13.0, airflow_min_m3s=lo, airflow_max_m3s=hi,
                                        heat_capacity_j_m3k=1150.0)
    want = [_airflow_oracle(float(p), float(z), 13.0, lo, hi, 1150.0) for p, z in zip(power, zone, strict=True)]
    assert got.tolist() == want
    assert lo in want and hi in want  # the minimum and the maximum branch are exercised
    assert lo == hi or any(lo < w < hi for w in want)  # and the unclipped one


@pytest.mark.parametrize(
    ("tz", "start", "hours"),
    [("America/Denver", dt.datetime(2024, 3, 9, 20, 0, tzinfo=dt.UTC), 24),  # spring forward inside
     ("America/Denver", dt.datetime(2024, 11, 2, 20, 0, tzinfo=dt.UTC), 30),  # fall back inside
     ("America/Denver", dt.datetime(2024, 6, 1, 0, 0, tzinfo=dt.UTC), 24),  # no change: one offset for all
     ("America/Denver", dt.datetime(2024, 1, 1, 0, 0, tzinfo=dt.UTC), 24 * 200),  # a training span, both changes
     ("Europe/London", dt.datetime(2024, 10, 26, 12, 0, tzinfo=dt.UTC), 36),
     ("Asia/Kolkata", dt.datetime(2024, 6, 15, 3, 45, tzinfo=dt.UTC), 24),
     ("Etc/GMT+7", dt.datetime(2024, 6, 15, 0, 0, tzinfo=dt.UTC), 48)],
)
def test_offsets_and_frames_equal_one_conversion_per_row(tz, start, hours) -> None:
    """utc_offsets_s (one conversion per end when they agree over a short span) and the frame built on
    it equal astimezone on every row, across DST changes."""
    from service.domain.frames import frame_for_building

    zone = ZoneInfo(tz)
    stamps = [start + STEP * i for i in range(hours * 4)]
    want = [int(t.astimezone(zone).utcoffset().total_seconds()) for t in stamps]
    secs = np.array([int(t.timestamp()) for t in stamps])
    np.testing.assert_array_equal(fc.utc_offsets_s(secs, zone), want)
    rows = [SimpleNamespace(ts=t, zone_temp_c=24.0, outdoor_temp_c=30.0, solar_w_m2=0.0, occupancy=1.0,
                            hvac_power_w=0.0, supply_airflow_m3s=0.0) for t in stamps]
    frame = frame_for_building(rows, zone)
    np.testing.assert_array_equal(frame.utc_offset_min, np.array(want) // 60)
    np.testing.assert_array_equal(frame.timestamps_utc.astype(np.int64), secs)


def test_a_building_rows_settings_are_built_once_and_an_orm_objects_each_time(session, make_building) -> None:
    """The decision's settings of a building (comfort band, HVAC limits, peak window): a plain row (what
    decisions get; immutable) is read once, an ORM object (which may change) every time."""
    from sqlalchemy import select

    from service.domain import decisions
    from service.storage.models import Building

    b = make_building()
    row = session.execute(select(*Building.__table__.columns).where(Building.id == b.id)).first()
    first = decisions._settings_of(row)
    assert decisions._settings_of(row) is first
    orm = session.get(Building, b.id)
    assert first.comfort.occupied_upper_c == orm.comfort_occupied_upper_c and first.peak.start == orm.peak_start
    before = decisions._settings_of(orm)
    orm.comfort_occupied_upper_c = before.comfort.occupied_upper_c + 1.0
    assert decisions._settings_of(orm).comfort.occupied_upper_c == before.comfort.occupied_upper_c + 1.0
