"""Occupancy schedule of paper Table 1: leave at U(7:00, 10:00), return at U(16:00, 20:00), every day.

The times are drawn per calendar day from a generator seeded by (seed, date), so a
day's schedule does not depend on where the run starts (warmup repeats the first
day, a week run and a summer run agree on their common days) and any consumer can
rebuild it from the seed. The schedule is evaluated at the start of each
15-minute interval (the value EnergyPlus is given for the step), so an interval
is occupied (1) or empty (0) as a whole: occupants leaving at 7:40 are home for
the 7:30 interval and gone from 7:45; arriving at 17:50 they count from 18:00.
"""

from __future__ import annotations

import random
from dataclasses import dataclass
from datetime import date, datetime, timedelta
from functools import lru_cache

STEP_MINUTES = 15


@dataclass(frozen=True)
class DaySchedule:
    """One day's schedule: home until `departure`, away, home again from `arrival` (local standard time)."""

    day: date
    departure_h: float  # hours after midnight, drawn from U(7, 10)
    arrival_h: float  # hours after midnight, drawn from U(16, 20)

    def occupied(self, interval_start_h: float) -> bool:
        """Return True if the 15-min interval starting `interval_start_h` hours after midnight is occupied."""
        return interval_start_h < self.departure_h or interval_start_h >= self.arrival_h


class OccupancySchedule:
    """Seeded per-day departure/arrival draws and the active setpoint they imply."""

    def __init__(
        self,
        seed: int = 0,
        *,
        departure_window_h: tuple[float, float] = (7.0, 10.0),
        arrival_window_h: tuple[float, float] = (16.0, 20.0),
        occupied_setpoint_c: float = 24.0,
        unoccupied_setpoint_c: float = 32.0,
    ) -> None:
        self.seed = seed
        self.departure_window_h = departure_window_h
        self.arrival_window_h = arrival_window_h
        self.occupied_setpoint_c = occupied_setpoint_c
        self.unoccupied_setpoint_c = unoccupied_setpoint_c
        self._day = lru_cache(maxsize=512)(self._draw)

    def _draw(self, day: date) -> DaySchedule:
        rng = random.Random(self.seed * 1_000_003 + day.toordinal())
        dep = rng.uniform(*self.departure_window_h)
        arr = rng.uniform(*self.arrival_window_h)
        return DaySchedule(day=day, departure_h=dep, arrival_h=arr)

    def day(self, day: date) -> DaySchedule:
        """Return the schedule drawn for `day`."""
        return self._day(day)

    def occupied(self, interval_start: datetime) -> bool:
        """Return True if the interval starting at `interval_start` (local standard time) is occupied."""
        hours = interval_start.hour + interval_start.minute / 60.0
        return self.day(interval_start.date()).occupied(hours)

    def setpoint_c(self, interval_start: datetime) -> float:
        """Return the active cooling setpoint of the interval starting at `interval_start`."""
        return self.occupied_setpoint_c if self.occupied(interval_start) else self.unoccupied_setpoint_c

    def occupancy_series(self, first_start: datetime, steps: int) -> list[float]:
        """Return 0/1 occupancy for `steps` consecutive intervals from `first_start` (tests, forecasts)."""
        step = timedelta(minutes=STEP_MINUTES)
        return [1.0 if self.occupied(first_start + k * step) else 0.0 for k in range(steps)]
