"""The baseline on-off rule and the airflow <-> thermal power conversion.

Sign convention (../shared/DESIGN.md): ``hvac_power_w`` is the thermal power
delivered to the zone air, positive = heating, negative = cooling. Supply air at
``supply_temp_c`` entering a zone at ``zone_temp_c`` delivers
``q = rho * cp * airflow * (T_supply - T_zone)``.
"""

from __future__ import annotations

import numpy as np

RHO_AIR_KG_M3 = 1.2  # air density used for conversions in the service (DESIGN.md)
CP_AIR_J_KGK = 1005.0  # specific heat of air, J/(kg K)
# rho * cp of supply air per volume flow, J/(m3 K): the default conversion until a building's own
# readings give theirs (estimate_air_heat_capacity). At altitude the air is thinner: ~990 for the
# EnergyPlus house in Denver (1600 m), where 1206 would deliver every planned power ~18 % short.
DEFAULT_AIR_HEAT_CAPACITY_J_M3K = RHO_AIR_KG_M3 * CP_AIR_J_KGK
MIN_FIT_ROWS = 20  # readings with substantial airflow needed to estimate the conversion
DEADBAND_C = 0.5  # paper Table 1: on-off with a 0.5 degC deadband
MIN_SUPPLY_DELTA_C = 0.5  # below this zone-supply difference supply air cannot cool: airflow 0


def baseline_on(*, zone_temp_c: float, setpoint_c: float, was_on: bool, deadband_c: float = DEADBAND_C) -> bool:
    """Decide the on-off baseline: on above setpoint + band/2, off below setpoint - band/2, else hold."""
    half = deadband_c / 2.0
    if zone_temp_c > setpoint_c + half:
        return True
    if zone_temp_c < setpoint_c - half:
        return False
    return was_on


def power_for_airflow_w(*, airflow_m3s: float, zone_temp_c: float, supply_temp_c: float,
                        heat_capacity_j_m3k: float = DEFAULT_AIR_HEAT_CAPACITY_J_M3K) -> float:
    """Return the thermal power (W, negative = cooling) that ``airflow_m3s`` of supply air delivers."""
    return heat_capacity_j_m3k * airflow_m3s * (supply_temp_c - zone_temp_c)


def airflows_for_powers_m3s(
    power_w: np.ndarray,
    zone_temp_c: np.ndarray,
    *,
    supply_temp_c: float,
    airflow_min_m3s: float,
    airflow_max_m3s: float,
    heat_capacity_j_m3k: float = DEFAULT_AIR_HEAT_CAPACITY_J_M3K,
) -> np.ndarray:
    """Return the supply airflow (m3/s) that delivers each ``power_w`` into a zone at ``zone_temp_c``,
    clipped to the building's limits (arrays of the same shape).

    Only cooling is possible with supply air colder than the zone: a non-negative power request, a
    non-finite input, or a zone no warmer than the supply air (within MIN_SUPPLY_DELTA_C) gives the
    minimum airflow; else ``-P / (rho*cp * dT)`` clipped to the limits.
    """
    power_w = np.asarray(power_w, dtype=float)
    delta_c = np.asarray(zone_temp_c, dtype=float) - supply_temp_c
    usable = np.isfinite(power_w) & np.isfinite(delta_c) & (power_w < 0) & (delta_c >= MIN_SUPPLY_DELTA_C)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        airflow = -power_w / (heat_capacity_j_m3k * delta_c)
    airflow = np.minimum(np.maximum(airflow, airflow_min_m3s), airflow_max_m3s)
    return np.where(usable, airflow, airflow_min_m3s)


def airflow_for_power_m3s(
    *, hvac_power_w: float, zone_temp_c: float, supply_temp_c: float, airflow_min_m3s: float, airflow_max_m3s: float,
    heat_capacity_j_m3k: float = DEFAULT_AIR_HEAT_CAPACITY_J_M3K,
) -> float:
    """:func:`airflows_for_powers_m3s` of one request."""
    return float(airflows_for_powers_m3s(
        np.array([hvac_power_w]), np.array([zone_temp_c]), supply_temp_c=supply_temp_c,
        airflow_min_m3s=airflow_min_m3s, airflow_max_m3s=airflow_max_m3s, heat_capacity_j_m3k=heat_capacity_j_m3k,
    )[0])


def full_airflow_cooling_w(zone_temp_c, *, heat_capacity_j_m3k: float, airflow_max_m3s: float,
                           supply_temp_c: float, upper_c: float) -> float:
    """The air system's largest cooling power (W, >= 0): full airflow into a zone at ``upper_c`` or at
    the warmest of ``zone_temp_c``, whichever is warmer. It bounds what a controller may command (the
    control law's and the MPC's u_max) and where the gate's checks beyond the data may move u."""
    t = np.asarray(zone_temp_c, dtype=float)
    warmest = max(upper_c, float(np.nanmax(t))) if np.isfinite(t).any() else upper_c
    return heat_capacity_j_m3k * airflow_max_m3s * max(warmest - supply_temp_c, 0.0)


def estimate_air_heat_capacity(zone_temp_c, supply_airflow_m3s, hvac_power_w, *, supply_temp_c: float,
                               min_delta_c: float = 2.0) -> float | None:
    """Estimate rho * cp of the supply air (J/(m3 K)) from consecutive readings, or None if too few.

    Readings on the 15-minute grid, oldest first: row i's airflow and mean power belong to the interval
    that ends at row i, and row i - 1's zone temperature is the one a decision for that interval sees.
    So the estimate is the median of ``-P_i / (V_i (T_{i-1} - T_supply))`` over the cooling intervals
    with at least a quarter of the largest airflow and a zone at least ``min_delta_c`` above the supply
    air: it absorbs the site's air density and the zone's cooling within the interval, which is what
    turning a planned power into an airflow needs.
    """
    t = np.asarray(zone_temp_c, dtype=float)
    v = np.asarray(supply_airflow_m3s, dtype=float)
    p = np.asarray(hvac_power_w, dtype=float)
    if t.size < 2 or not (v.size == t.size == p.size):
        return None
    delta = t[:-1] - supply_temp_c
    v1, p1 = v[1:], p[1:]
    vmax = float(np.nanmax(v1)) if np.isfinite(v1).any() else 0.0
    ok = np.isfinite(delta) & np.isfinite(v1) & np.isfinite(p1) & (delta >= min_delta_c) & (p1 < 0)
    ok &= v1 >= 0.25 * vmax if vmax > 0 else np.zeros_like(ok)
    if int(ok.sum()) < MIN_FIT_ROWS:
        return None
    k = float(np.median(-p1[ok] / (v1[ok] * delta[ok])))
    # A plausible rho * cp (sea level ~1206; 3000 m ~ 0.9 kg/m3): anything else is bad data, not air.
    return k if 600.0 <= k <= 1500.0 else None
