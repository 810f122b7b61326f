"""KPIs of a run, as a pure function over readings rows (BOPTEST-style units).

Importable without EnergyPlus: `compute_kpis(rows, ...)` takes the rows of
readings.csv (dicts; numbers may be strings as csv.DictReader gives them) and
returns a JSON-ready dict. `days=` restricts every figure to some days, e.g.
the days after the first champion model in the closed-loop demo:

    compute_kpis(rows, days=lambda d: d > first_champion_day)

Conventions:
- a row describes the 15-minute interval ENDING at its timestamp; the row's
  day is the date of the interval's start (the 00:00 row closes the previous day);
- the active setpoint of a row is `occupied_setpoint_c` if its occupancy > 0,
  else `unoccupied_setpoint_c` (paper Table 1: 24 / 32 C), unless `setpoints`
  gives one per row;
- violation = max(0, zone_temp_c - setpoint) * 0.25 h per row, in degC*h, with
  the zone temperature at the end of the interval (rectangle rule);
- cooling power = max(0, -hvac_power_w) (hvac_power_w is negative for cooling);
- the peak window is 15:00-18:00 local time: the intervals that START in
  [15:00, 18:00).
"""

from __future__ import annotations

import statistics
from collections.abc import Callable, Collection, Iterable, Mapping, Sequence
from datetime import date, datetime, time, timedelta
from typing import Any

STEP = timedelta(minutes=15)
STEP_HOURS = 0.25
PAPER_EXAMPLE_DAY_VIOLATION_CH = 14.0  # paper section 3.5, baseline on its example day


def _timestamp(value: Any) -> datetime:
    return value if isinstance(value, datetime) else datetime.fromisoformat(str(value))


def _day_filter(days: Collection[date] | Callable[[date], bool] | None) -> Callable[[date], bool]:
    if days is None:
        return lambda d: True
    if callable(days):
        return days
    allowed = set(days)
    return lambda d: d in allowed


def compute_kpis(
    rows: Iterable[Mapping[str, Any]],
    *,
    occupied_setpoint_c: float = 24.0,
    unoccupied_setpoint_c: float = 32.0,
    setpoints: Sequence[float] | None = None,
    peak_start: time = time(15, 0),
    peak_end: time = time(18, 0),
    days: Collection[date] | Callable[[date], bool] | None = None,
    recovery_band_c: float = 0.25,
) -> dict[str, Any]:
    """Return comfort, energy and peak KPIs of readings rows (optionally of some days only)."""
    keep = _day_filter(days)
    occ_viol: dict[str, float] = {}
    total_viol: dict[str, float] = {}
    energy_wh = 0.0
    daily_peak_w: dict[str, float] = {}
    steps = 0
    first: datetime | None = None
    last: datetime | None = None
    arrival_temps: list[float] = []
    recovery_hours: list[float] = []
    prev_occupied: bool | None = None
    prev_temp: float | None = None
    recovering_since: datetime | None = None
    for i, row in enumerate(rows):
        ts = _timestamp(row["timestamp"])
        start = ts - STEP
        temp = float(row["zone_temp_c"])
        occupied = float(row["occupancy"]) > 0.0
        if setpoints is not None:
            setpoint = float(setpoints[i])
        else:
            setpoint = occupied_setpoint_c if occupied else unoccupied_setpoint_c
        day = start.date()
        if not keep(day):
            prev_occupied, prev_temp, recovering_since = occupied, temp, None
            continue
        key = day.isoformat()
        steps += 1
        first = first or ts
        last = ts
        cooling_w = max(0.0, -float(row["hvac_power_w"]))
        excess = max(0.0, temp - setpoint) * STEP_HOURS
        occ_viol.setdefault(key, 0.0)
        total_viol[key] = total_viol.get(key, 0.0) + excess
        if occupied:
            occ_viol[key] += excess
        energy_wh += cooling_w * STEP_HOURS
        if peak_start <= start.time() < peak_end:
            daily_peak_w[key] = max(daily_peak_w.get(key, 0.0), cooling_w)
        # Arrival: an unoccupied interval followed by an occupied one; the temperature the
        # occupants find is the zone temperature at the start of their first interval.
        if occupied and prev_occupied is False and prev_temp is not None:
            arrival_temps.append(prev_temp)
            recovering_since = start if prev_temp > setpoint + recovery_band_c else None
        if recovering_since is not None:
            if not occupied:
                recovering_since = None
            elif temp <= setpoint + recovery_band_c:
                recovery_hours.append((ts - recovering_since).total_seconds() / 3600.0)
                recovering_since = None
        prev_occupied, prev_temp = occupied, temp

    daily = list(occ_viol.values())
    peaks = list(daily_peak_w.values())
    return {
        "steps": steps,
        "days": len(occ_viol),
        "first_timestamp": first.isoformat() if first else None,
        "last_timestamp": last.isoformat() if last else None,
        "occupied_setpoint_c": occupied_setpoint_c,
        "unoccupied_setpoint_c": unoccupied_setpoint_c,
        "occupied_violation_ch": round(sum(daily), 3),
        "occupied_violation_ch_per_day": {k: round(v, 3) for k, v in occ_viol.items()},
        "occupied_violation_ch_daily_median": round(statistics.median(daily), 3) if daily else 0.0,
        "occupied_violation_ch_daily_max": round(max(daily), 3) if daily else 0.0,
        "days_with_occupied_violation_ge_14_ch": sum(1 for v in daily if v >= PAPER_EXAMPLE_DAY_VIOLATION_CH),
        "total_violation_ch": round(sum(total_viol.values()), 3),
        "cooling_energy_kwh": round(energy_wh / 1000.0, 3),
        "peak_window": f"{peak_start:%H:%M}-{peak_end:%H:%M}",
        "peak_cooling_kw": round(max(peaks) / 1000.0, 3) if peaks else 0.0,
        "peak_cooling_kw_daily_mean": round(sum(peaks) / len(peaks) / 1000.0, 3) if peaks else 0.0,
        "zone_temp_at_arrival_c_mean": round(statistics.fmean(arrival_temps), 3) if arrival_temps else None,
        "recovery_hours_after_arrival_mean": round(statistics.fmean(recovery_hours), 3)
        if recovery_hours
        else None,
        "recovery_hours_after_arrival_max": round(max(recovery_hours), 3) if recovery_hours else None,
    }


def read_readings_csv(path: Any) -> list[dict[str, str]]:
    """Return the rows of a readings.csv (strings; compute_kpis converts)."""
    import csv

    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def prediction_errors(
    decisions: Iterable[Mapping[str, Any]],
    readings: Iterable[Mapping[str, Any]],
    *,
    days: Collection[date] | Callable[[date], bool] | None = None,
    leads: Sequence[int] = (1, 4, 16),
) -> dict[str, Any]:
    """The closed loop's prediction and delivery errors of the service's plans (decisions.csv rows).

    For each lead k: the plan's predicted zone temperature k steps ahead against the reading of that
    time (error = measured - predicted: positive = the house was warmer than planned), mean (the bias)
    and mean absolute. And the planned power of each interval against the power the reading says was
    delivered (positive error = less cooling than planned).
    """
    keep = _day_filter(days)
    measured = {_timestamp(r["timestamp"]): float(r["zone_temp_c"]) for r in readings}
    delivered = {_timestamp(r["timestamp"]): float(r["hvac_power_w"]) for r in readings}
    errors: dict[int, list[float]] = {k: [] for k in leads}
    power: list[float] = []
    for d in decisions:
        end = _timestamp(d["timestamp"])
        if not keep((end - STEP).date()):
            continue
        for k in leads:
            text = d.get(f"predicted_{k}_zone_temp_c")
            actual = measured.get(end + (k - 1) * STEP)
            if text not in (None, "") and actual is not None:
                errors[k].append(actual - float(text))
        planned = d.get("planned_power_w")
        if planned not in (None, "") and end in delivered:
            power.append(delivered[end] - float(planned))
    out: dict[str, Any] = {}
    for k, e in errors.items():
        out[f"lead_{k}"] = {"n": len(e), "bias_c": round(statistics.fmean(e), 4) if e else None,
                            "mae_c": round(statistics.fmean(abs(x) for x in e), 4) if e else None}
    out["delivery"] = {"n": len(power), "bias_w": round(statistics.fmean(power), 1) if power else None,
                       "mae_w": round(statistics.fmean(abs(x) for x in power), 1) if power else None}
    return out
