"""The epJSON house took effect: EnergyPlus's own .eio report, read back (unknown fields are ignored silently)."""

from __future__ import annotations

from datetime import date
from pathlib import Path

import pytest

from simulator_bridge.building import HouseConfig, build_epjson, roof_u_value, wall_u_value
from simulator_bridge.engine import SimulationResult
from simulator_bridge.weather import read_epw, resolve_weather


def eio_lines(result: SimulationResult, prefix: str) -> list[list[str]]:
    eio = Path(result.files["readings"]).parent / "eplus" / "eplusout.eio"
    rows = []
    for line in eio.read_text().splitlines():
        if line.strip().startswith(prefix):
            rows.append([f.strip() for f in line.split(",")])
    assert rows, f"no {prefix!r} line in {eio}"
    return rows


def test_zone_geometry_and_windows(baseline_week: SimulationResult) -> None:
    (zone,) = eio_lines(baseline_week, "Zone Information")
    # ..., volume, inside convection, outside convection, floor area, ext gross wall, ext net wall, window area, ...
    volume, floor, gross_wall, net_wall, windows = (float(zone[i]) for i in (19, 22, 23, 24, 25))
    assert floor == pytest.approx(180.0)
    assert volume == pytest.approx(180.0 * 2.7)
    assert windows == pytest.approx(21.0, abs=0.05)
    assert gross_wall - net_wall == pytest.approx(windows, abs=0.05)
    (window,) = eio_lines(baseline_week, "WindowConstruction")
    assert float(window[5]) == pytest.approx(1.8, abs=0.01)  # U
    assert float(window[8]) == pytest.approx(0.35, abs=0.005)  # SHGC


def test_envelope_u_values_and_internal_mass(baseline_week: SimulationResult) -> None:
    surfaces = {row[1]: row for row in eio_lines(baseline_week, "HeatTransfer Surface")}
    house = HouseConfig()
    # "U-Factor with film" column, W/(m2 K)
    assert float(surfaces["SOUTH WALL"][7]) == pytest.approx(0.31, abs=0.01)
    assert float(surfaces["SOUTH WALL"][7]) == pytest.approx(wall_u_value(house), abs=0.01)
    assert float(surfaces["ROOF"][7]) == pytest.approx(roof_u_value(house), abs=0.01)
    assert surfaces["SLAB"][17] == "Ground"
    assert surfaces["PARTITIONS AND FURNITURE"][2] == "Internal Mass"
    assert float(surfaces["PARTITIONS AND FURNITURE"][9]) == pytest.approx(house.internal_mass_area_m2)
    ctf = {row[1]: row for row in eio_lines(baseline_week, "Construction CTF")}
    assert float(ctf["EXTERIOR WALL"][9]) == pytest.approx(house.wall_solar_absorptance)
    assert float(ctf["ROOF"][9]) == pytest.approx(house.roof_solar_absorptance)


def test_internal_gains_infiltration_hvac_and_site(baseline_week: SimulationResult) -> None:
    (people,) = eio_lines(baseline_week, "People Internal Gains Nominal")
    assert people[2] == "OCCUPANCY" and float(people[5]) == pytest.approx(3.0)
    (lights,) = eio_lines(baseline_week, "Lights Internal Gains Nominal")
    assert lights[2] == "OCCUPANCY" and float(lights[6]) == pytest.approx(2.5 * 180)
    plugs = {row[1]: row for row in eio_lines(baseline_week, "ElectricEquipment Internal Gains Nominal")}
    assert plugs["PLUGS"][2] == "OCCUPANCY" and float(plugs["PLUGS"][6]) == pytest.approx(4.0 * 180)
    assert plugs["STANDBY PLUGS"][2] == "ALWAYS ON"
    (infiltration,) = eio_lines(baseline_week, "ZoneInfiltration Airflow Stats Nominal")
    assert float(infiltration[10]) == pytest.approx(0.25)  # ACH
    (sizing,) = eio_lines(baseline_week, "Component Sizing Information")
    assert sizing[2] == "HOUSE IDEAL LOADS" and float(sizing[4]) == pytest.approx(0.16)
    (steps,) = eio_lines(baseline_week, "Timesteps per Hour")
    assert int(steps[1]) == 4
    (site,) = eio_lines(baseline_week, "Site:Location")
    assert float(site[4]) == -7.0 and float(site[5]) == 1726.0
    err = (Path(baseline_week.files["readings"]).parent / "eplus" / "eplusout.err").read_text()
    assert "0 Severe Errors" in err
    warnings = [ln for ln in err.splitlines() if "** Warning **" in ln]
    # Only "no reporting elements" (the bridge reads through the API, not output files): in particular
    # no supersaturation flood from the 13 C supply air (ConstantSupplyHumidityRatio, TESTBED.md).
    assert len(warnings) <= 1, warnings


def test_house_options() -> None:
    house = HouseConfig().with_overrides({"window_area_m2": 30, "occupants": 4})
    assert house.window_area_m2 == 30.0 and house.occupants == 4.0
    with pytest.raises(ValueError, match="unknown house option.*'colour'.*valid: floor_area_m2"):
        HouseConfig().with_overrides({"colour": 1})


def test_location_comes_from_the_epw_header() -> None:
    weather = read_epw(resolve_weather("usa_az_phoenix"))
    model = build_epjson(house=HouseConfig(), weather=weather, start=date(2017, 6, 1), end=date(2017, 6, 7))
    (loc,) = model["Site:Location"].values()
    assert loc == {"latitude": 33.45, "longitude": -111.98, "time_zone": -7.0, "elevation": 337.0}
    (period,) = model["RunPeriod"].values()
    assert (period["begin_month"], period["begin_day_of_month"], period["end_day_of_month"]) == (6, 1, 7)
    assert model["Timestep"]["Timestep 1"]["number_of_timesteps_per_hour"] == 4
    assert "SizingPeriod:DesignDay" not in model
