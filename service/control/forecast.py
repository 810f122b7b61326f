"""Horizon inputs for the control law: occupancy, comfort band, price, weather persistence.

Time convention: a horizon step ``k`` (1..K) is the 15-minute interval that ENDS at
``at + k * 15 min`` (the reading convention of ../shared/DESIGN.md). Its *slot* is the
local time of day of the interval's start, ``0..95``.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Sequence
from typing import Protocol
from zoneinfo import ZoneInfo

import numpy as np

STEP = dt.timedelta(minutes=15)
SLOTS_PER_DAY = 96
OCCUPIED_PROB_THRESHOLD = 0.2  # a slot counts as occupied when at least 20 % of recent days were
CONSERVATIVE_LEAD_STEPS = 2  # treat the 30 min before a likely-occupied slot as occupied too


def slot_of_interval_end(ts: dt.datetime, tz: ZoneInfo) -> int:
    """Return the local time-of-day slot (0..95) of the interval that ends at ``ts``."""
    start = (ts - STEP).astimezone(tz)
    return (start.hour * 60 + start.minute) // 15


def horizon_timestamps(at: dt.datetime, steps: int) -> list[dt.datetime]:
    """Return the interval-end timestamps of the ``steps`` intervals that follow ``at``."""
    offsets = _OFFSETS if steps <= len(_OFFSETS) else [STEP * (k + 1) for k in range(steps)]
    return list(map(at.__add__, offsets[:steps]))


_OFFSETS = [STEP * (k + 1) for k in range(4 * SLOTS_PER_DAY)]  # the offsets of the steps of up to 4 days


def typical_day_occupancy(slots: np.ndarray, occupancy: np.ndarray) -> np.ndarray:
    """Return, per slot (96,), the fraction of observed intervals with anyone present (NaN where unseen)."""
    present = (np.asarray(occupancy, dtype=float) > 0.0).astype(float)
    sums = np.bincount(np.asarray(slots, dtype=int), weights=present, minlength=SLOTS_PER_DAY)
    counts = np.bincount(np.asarray(slots, dtype=int), minlength=SLOTS_PER_DAY)
    with np.errstate(invalid="ignore", divide="ignore"):
        prob = np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)
    return prob


def occupied_mask(
    prob_per_slot: np.ndarray,
    horizon_slots: np.ndarray,
    *,
    threshold: float = OCCUPIED_PROB_THRESHOLD,
    lead_steps: int = CONSERVATIVE_LEAD_STEPS,
) -> np.ndarray:
    """Return a boolean (K,) mask of horizon steps to treat as occupied.

    Conservative by design: an unseen slot counts as occupied (no data, no
    assumption that nobody is home), and every likely-occupied slot also marks the
    ``lead_steps`` before it, so the zone is cool when the occupants arrive.
    """
    p = prob_per_slot[np.asarray(horizon_slots, dtype=int)]
    occ = np.isnan(p) | (p >= threshold)
    out = occ.copy()
    for lead in range(1, lead_steps + 1):
        out[:-lead] |= occ[lead:]
    return out


def comfort_upper_c(mask: np.ndarray, *, occupied_upper_c: float, unoccupied_upper_c: float) -> np.ndarray:
    """Return the active upper comfort bound per horizon step (K,) in degC."""
    return np.where(mask, occupied_upper_c, unoccupied_upper_c).astype(float)


def utc_offsets_s(secs: np.ndarray, tz: ZoneInfo) -> np.ndarray:
    """Return the UTC offset (seconds east) of ``tz`` at each instant of ``secs`` (epoch seconds, ascending).

    A decision's rows span a day or two: when the first and the last instant have the same offset and lie
    at most two days apart, every instant between has it too (a zone's offset changes at most twice a
    year, months apart), so one conversion per end stands for all. Otherwise (a DST change inside, a long
    span) each instant is converted, exactly as ``datetime.astimezone`` does.
    """
    secs = np.asarray(secs, dtype=np.int64)
    n = len(secs)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    first, last = _offset_s(int(secs[0]), tz), _offset_s(int(secs[-1]), tz)
    if first == last and int(secs[-1]) - int(secs[0]) <= _SAME_OFFSET_SPAN_S:
        return np.full(n, first, dtype=np.int64)
    return np.fromiter((_offset_s(int(s), tz) for s in secs), dtype=np.int64, count=n)


_SAME_OFFSET_SPAN_S = 2 * 86400


def _offset_s(epoch_s: int, tz: ZoneInfo) -> int:
    offset = dt.datetime.fromtimestamp(epoch_s, tz).utcoffset()
    return 0 if offset is None else int(offset.total_seconds())


def horizon_calendar(
    horizon_ends: Sequence[dt.datetime] | np.ndarray,
    tz: ZoneInfo,
    *,
    peak_start: dt.time,
    peak_end: dt.time,
    peak_price: float = 3.0,
    offpeak_price: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Return (local time-of-day slot (K,), relative energy price (K,)) of the horizon steps: the slot
    as :func:`slot_of_interval_end`, the price high where the interval STARTS inside the peak window.
    Array arithmetic on the local clock (offsets from :func:`utc_offsets_s`), no conversion per step.
    ``horizon_ends``: aware datetimes, or their epoch seconds as an integer array."""
    if isinstance(horizon_ends, np.ndarray):
        ends = horizon_ends.astype(np.int64)
    else:
        ends = np.fromiter((e.timestamp() for e in horizon_ends), dtype=np.float64, count=len(horizon_ends))
    starts = ends.astype(np.int64) - int(STEP.total_seconds())
    local_s = (starts + utc_offsets_s(starts, tz)) % 86400
    slots = (local_s // int(STEP.total_seconds())).astype(int)
    lo, hi = _seconds_of_day(peak_start), _seconds_of_day(peak_end)
    price = np.where((local_s >= lo) & (local_s < hi), peak_price, offpeak_price).astype(float)
    return slots, price


def _seconds_of_day(t: dt.time) -> float:
    return t.hour * 3600 + t.minute * 60 + t.second + t.microsecond / 1e6


class WeatherRow(Protocol):
    """What the persistence forecast reads of a reading (a Reading, or a row of its columns)."""

    ts: dt.datetime
    outdoor_temp_c: float
    solar_w_m2: float


def persistence_weather(at: dt.datetime, rows: Sequence[WeatherRow], steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Return (outdoor_temp_c, solar_w_m2) for the ``steps`` intervals after ``at`` from the measured day.

    The documented persistence forecast: step k takes the reading 24 h earlier (same interval
    yesterday); where that is missing, the latest reading. ``rows`` are readings ordered by time
    (interval-end timestamps, aware). :func:`persistence_from_arrays` is the rule, on columns.
    """
    if not rows:
        raise ValueError("persistence forecast needs at least one reading")
    secs = np.fromiter((r.ts.timestamp() for r in rows), dtype=np.float64, count=len(rows))
    return persistence_from_arrays(
        at.timestamp(), secs,
        np.fromiter((r.outdoor_temp_c for r in rows), dtype=np.float64, count=len(rows)),
        np.fromiter((r.solar_w_m2 for r in rows), dtype=np.float64, count=len(rows)),
        steps,
    )


def persistence_from_arrays(
    at_s: float, secs: np.ndarray, outdoor_temp_c: np.ndarray, solar_w_m2: np.ndarray, steps: int
) -> tuple[np.ndarray, np.ndarray]:
    """The persistence forecast of :func:`persistence_weather` from columns: ``secs`` the readings'
    interval-end epoch seconds (ascending), the two weather columns beside them."""
    if len(secs) == 0:
        raise ValueError("persistence forecast needs at least one reading")
    temp = np.full(steps, outdoor_temp_c[-1], dtype=float)
    solar = np.full(steps, solar_w_m2[-1], dtype=float)
    # Step k (0-based) ends at at + (k + 1) * STEP; the same interval yesterday ends at yesterday + (k + 1) * STEP.
    step_s = STEP.total_seconds()
    offset_s = np.asarray(secs, dtype=np.float64) - (at_s - 86400.0)
    k = np.floor_divide(offset_s, step_s).astype(np.int64) - 1
    hit = (k >= 0) & (k < steps) & (offset_s == (k + 1) * step_s)
    # An exact grid match per step: distinct timestamps never share a step.
    temp[k[hit]] = outdoor_temp_c[hit]
    solar[k[hit]] = solar_w_m2[hit]
    return temp, solar
