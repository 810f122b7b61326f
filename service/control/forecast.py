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
    return [at + STEP * (k + 1) for k in range(steps)]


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


def horizon_calendar(
    horizon_ends: list[dt.datetime],
    tz: ZoneInfo,
    *,
    peak_start: dt.time,
    peak_end: dt.time,
    peak_price: float = 3.0,
    offpeak_price: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Return (local time-of-day slot (K,), relative energy price (K,)) of the horizon steps: the slot
    as :func:`slot_of_interval_end`, the price high where the interval STARTS inside the peak window.
    One local-time conversion per step for both."""
    starts = [(end - STEP).astimezone(tz) for end in horizon_ends]
    slots = np.array([(s.hour * 60 + s.minute) // 15 for s in starts], dtype=int)
    price = np.array([peak_price if peak_start <= s.time() < peak_end else offpeak_price for s in starts],
                     dtype=float)
    return slots, price


class WeatherRow(Protocol):
    """What the persistence forecast reads of a reading (a Reading, or a row of its columns)."""

    ts: dt.datetime
    outdoor_temp_c: float
    solar_w_m2: float


def persistence_weather(at: dt.datetime, rows: Sequence[WeatherRow], steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Return (outdoor_temp_c, solar_w_m2) for the ``steps`` intervals after ``at`` from the measured day.

    The documented persistence forecast: step k takes the reading 24 h earlier (same interval
    yesterday); where that is missing, the latest reading. ``rows`` are readings ordered by time
    (interval-end timestamps, aware); one pass over them, no per-step lookup.
    """
    if not rows:
        raise ValueError("persistence forecast needs at least one reading")
    latest = rows[-1]
    temp = np.full(steps, latest.outdoor_temp_c, dtype=float)
    solar = np.full(steps, latest.solar_w_m2, dtype=float)
    # Step k (0-based) ends at at + (k + 1) * STEP; the same interval yesterday ends at yesterday + (k + 1) * STEP.
    yesterday = at - dt.timedelta(days=1)
    step_s = STEP.total_seconds()
    for r in rows:
        offset_s = (r.ts - yesterday).total_seconds()
        k = int(offset_s // step_s) - 1
        if 0 <= k < steps and offset_s == (k + 1) * step_s:
            temp[k], solar[k] = r.outdoor_temp_c, r.solar_w_m2
    return temp, solar
