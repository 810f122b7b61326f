"""The baseline on-off rule and the airflow <-> thermal power conversion.

Sign convention (../shared/DESIGN.md): ``hvac_power_w`` is the thermal power
delivered to the zone air, positive = heating, negative = cooling. Supply air at
``supply_temp_c`` entering a zone at ``zone_temp_c`` delivers
``q = rho * cp * airflow * (T_supply - T_zone)``.
"""

from __future__ import annotations

import math

RHO_AIR_KG_M3 = 1.2  # air density used for conversions in the service (DESIGN.md)
CP_AIR_J_KGK = 1005.0  # specific heat of air, J/(kg K)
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


def power_for_airflow_w(*, airflow_m3s: float, zone_temp_c: float, supply_temp_c: float) -> float:
    """Return the thermal power (W, negative = cooling) that ``airflow_m3s`` of supply air delivers."""
    return RHO_AIR_KG_M3 * CP_AIR_J_KGK * airflow_m3s * (supply_temp_c - zone_temp_c)


def airflow_for_power_m3s(
    *, hvac_power_w: float, zone_temp_c: float, supply_temp_c: float, airflow_min_m3s: float, airflow_max_m3s: float
) -> float:
    """Return the supply airflow (m3/s) that delivers ``hvac_power_w``, clipped to the building's limits.

    Only cooling is possible with supply air colder than the zone: a non-negative
    power request, a non-finite input, or a zone no warmer than the supply air
    (within MIN_SUPPLY_DELTA_C) gives the minimum airflow.
    """
    delta_c = zone_temp_c - supply_temp_c
    if not (math.isfinite(hvac_power_w) and math.isfinite(delta_c)) or hvac_power_w >= 0 or delta_c < MIN_SUPPLY_DELTA_C:
        return airflow_min_m3s
    airflow = -hvac_power_w / (RHO_AIR_KG_M3 * CP_AIR_J_KGK * delta_c)
    return min(max(airflow, airflow_min_m3s), airflow_max_m3s)
