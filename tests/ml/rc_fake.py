"""A fake building for unit tests: a two-node RC thermal model with the paper's on-off controller.

Only for tests of pure ML logic; the real testbed is EnergyPlus (simulator_bridge).
Air node (zone air + furniture) and a mass node (envelope), 1-minute Euler
sub-steps, readings every 15 minutes with the conventions of DESIGN.md
(zone temp at the interval's end, interval-mean inputs, u < 0 = cooling).
Controller (paper Table 1): setpoint 24 degC occupied / 32 degC unoccupied,
0.5 degC deadband, supply air 13 degC at 0.16 m3/s when on.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone

import numpy as np

from service.ml.data import COLUMNS, ReadingsFrame

RHO_CP = 1.2 * 1005.0  # J/(m3 K)


@dataclass
class RCParams:
    c_air_j_k: float = 3.0e6  # air + furniture heat capacity
    c_mass_j_k: float = 3.0e7  # envelope mass heat capacity
    ua_air_out_w_k: float = 60.0  # infiltration + windows
    ua_air_mass_w_k: float = 400.0  # interior surfaces
    ua_mass_out_w_k: float = 120.0  # walls/roof
    solar_area_m2: float = 3.0  # effective aperture, W per W/m2
    solar_to_air: float = 0.3  # share of solar gain reaching the air directly
    q_internal_w: float = 400.0  # at full occupancy
    q_base_w: float = 150.0  # equipment always on
    supply_temp_c: float = 13.0
    airflow_max_m3s: float = 0.16
    deadband_c: float = 0.5
    occupied_sp_c: float = 24.0
    unoccupied_sp_c: float = 32.0


def weather(n_steps: int, rng: np.random.Generator, hours: np.ndarray):
    """Outdoor temp (degC) and solar (W/m2) per step: daily cycle with day-to-day variation."""
    day = (np.arange(n_steps) // 96).astype(int)
    n_days = day.max() + 1
    t_mean = 22.0 + rng.normal(0, 2.0, n_days)
    t_amp = 7.0 + rng.normal(0, 1.0, n_days)
    cloud = np.clip(rng.uniform(0.4, 1.05, n_days), 0, 1)
    tout = t_mean[day] + t_amp[day] * np.sin(2 * np.pi * (hours - 9.0) / 24.0) + rng.normal(0, 0.3, n_steps)
    solar = 900.0 * cloud[day] * np.clip(np.sin(np.pi * (hours - 6.0) / 13.0), 0, None)
    return tout, solar


def occupancy_schedule(n_steps: int, rng: np.random.Generator, hours: np.ndarray) -> np.ndarray:
    """1 at home, 0 away between depart ~ U(7, 10) h and arrive ~ U(16, 20) h (paper Table 1)."""
    day = (np.arange(n_steps) // 96).astype(int)
    n_days = day.max() + 1
    dep = rng.uniform(7, 10, n_days)
    arr = rng.uniform(16, 20, n_days)
    away = (hours >= dep[day]) & (hours < arr[day])
    return np.where(away, 0.0, 1.0)


def simulate(days: int = 10, seed: int = 0, params: RCParams | None = None,
             start: datetime | None = None, hvac_power_w: np.ndarray | None = None,
             noise_c: float = 0.02) -> ReadingsFrame:
    """Simulate ``days`` of readings; with ``hvac_power_w`` given, apply it open-loop instead of the controller."""
    p = params or RCParams()
    rng = np.random.default_rng(seed)
    tz = timezone(timedelta(hours=-7))
    start = start or datetime(2017, 6, 1, 0, 15, tzinfo=tz)
    n = days * 96
    hours_end = ((np.arange(n) + 1) * 0.25 + start.hour + start.minute / 60.0 - 0.25) % 24.0
    hours_mid = (hours_end - 0.125) % 24.0
    tout, solar = weather(n, rng, hours_mid)
    occ = occupancy_schedule(n, rng, hours_mid)
    ta, tm, on = 25.0, 25.0, False
    temp = np.zeros(n)
    power = np.zeros(n)
    flow = np.zeros(n)
    sub = 15
    dt = 60.0
    for k in range(n):
        sp = p.occupied_sp_c if occ[k] > 0.5 else p.unoccupied_sp_c
        if hvac_power_w is None:
            if ta > sp + p.deadband_c / 2:
                on = True
            elif ta < sp - p.deadband_c / 2:
                on = False
            airflow = p.airflow_max_m3s if on else 0.0
        else:
            airflow = 0.0
        q_sum = 0.0
        for _ in range(sub):
            if hvac_power_w is None:
                q = RHO_CP * airflow * (p.supply_temp_c - ta)
            else:
                q = float(hvac_power_w[k])
            q_sol = p.solar_area_m2 * solar[k]
            dta = (p.ua_air_out_w_k * (tout[k] - ta) + p.ua_air_mass_w_k * (tm - ta) + p.solar_to_air * q_sol
                   + p.q_internal_w * occ[k] + p.q_base_w + q) / p.c_air_j_k
            dtm = (p.ua_air_mass_w_k * (ta - tm) + p.ua_mass_out_w_k * (tout[k] - tm)
                   + (1 - p.solar_to_air) * q_sol) / p.c_mass_j_k
            ta += dt * dta
            tm += dt * dtm
            q_sum += q
        temp[k] = ta + rng.normal(0, noise_c)
        power[k] = q_sum / sub
        flow[k] = airflow
    secs = int(start.timestamp()) + np.arange(n) * 900
    return ReadingsFrame(
        timestamps_utc=secs.astype("datetime64[s]"), utc_offset_min=np.full(n, -420, dtype=np.int64),
        zone_temp_c=temp, outdoor_temp_c=tout, solar_w_m2=solar, occupancy=occ, hvac_power_w=power,
        supply_airflow_m3s=flow,
    )


def write_csv(frame: ReadingsFrame, path) -> None:
    """Write a frame as a readings CSV with exactly the contract's columns."""
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(COLUMNS)
        for rec in frame.records():
            w.writerow([rec[c] for c in COLUMNS])
