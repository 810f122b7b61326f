"""The virtual house, written as an epJSON dict from plain Python (no pydantic model import).

A single-family house as one conditioned zone: a rectangular box with
wood-frame walls, an insulated roof, a slab on grade, windows on all four
facades, internal mass, 3 occupants, lights and plugs that follow the
occupancy schedule, infiltration, and an ideal-loads air system that only
cools (13 C supply air, 0-0.16 m3/s, airflow actuated from Python).

TESTBED.md describes the house this reproduces (180 m2, 2.7 m, wall U ~ 0.31,
about 21 m2 of SHGC 0.35 windows, 0.25 ACH). EnergyPlus ignores unknown epJSON
field names silently, so tests/bridge/test_building.py checks in the .eio
report that each object took effect.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from datetime import date
from typing import Any

from .weather import WeatherFile

# Object names the engine's handles refer to.
ZONE_NAME = "House"
IDEAL_LOADS_NAME = "House Ideal Loads"
OCCUPANCY_SCHEDULE = "Occupancy"  # Schedule:Constant actuated to 0/1 every step
SUPPLY_AIR_TEMP_C = 13.0  # paper Table 1
MAX_AIRFLOW_M3S = 0.16  # paper Table 1
SUPPLY_HUMIDITY_RATIO = 0.0105  # kg/kg; ConstantSupplyHumidityRatio (TESTBED.md: "None" floods warnings)

_FILM_R_WALL = 0.12 + 0.03  # inside + outside surface film, m2K/W (ASHRAE Fundamentals ch. 26)
_FILM_R_ROOF = 0.10 + 0.03


@dataclass(frozen=True)
class HouseConfig:
    """Envelope and internal-gain options of the virtual house (defaults tuned to TESTBED.md)."""

    floor_area_m2: float = 180.0  # conditioned floor area, one storey
    aspect_ratio: float = 1.25  # east-west length / north-south depth
    ceiling_height_m: float = 2.7  # zone height
    north_axis_deg: float = 0.0  # building rotation, degrees clockwise from true north
    window_area_m2: float = 21.0  # total glazing, split by facade wall area (same WWR on each facade)
    window_u_w_m2k: float = 1.8  # double glazing, low-e
    window_shgc: float = 0.35  # solar heat gain coefficient
    wall_insulation_r_m2k_w: float = 2.8  # cavity batt; with siding, sheathing, gypsum, films: U ~ 0.31
    roof_insulation_r_m2k_w: float = 5.3  # U ~ 0.18
    slab_insulation_r_m2k_w: float = 1.0  # under-slab board
    wall_solar_absorptance: float = 0.4  # light siding
    roof_solar_absorptance: float = 0.4  # light ("cool") shingles
    infiltration_ach: float = 0.25  # air changes per hour, constant
    occupants: float = 3.0  # design occupancy (the schedule is 0/1 of this)
    activity_w_per_person: float = 120.0  # total metabolic heat per person, W
    lights_w_m2: float = 2.5  # follows the occupancy schedule
    plugs_w_m2: float = 4.0  # follows the occupancy schedule
    standby_plugs_w: float = 150.0  # always on (fridge, standby)
    internal_mass_area_m2: float = 400.0  # partitions and furniture, exposed area (both sides counted)
    ground_temp_offset_c: float = (
        0.5  # added to the soil temperature under the slab (EPW 0.5 m, clamped 15-25 C)
    )

    @classmethod
    def field_names(cls) -> list[str]:
        """Return the option names (for CLI `--house KEY=VALUE`)."""
        return [f.name for f in fields(cls)]

    def with_overrides(self, overrides: dict[str, float]) -> HouseConfig:
        """Return a copy with some options replaced; ValueError on unknown names."""
        unknown = sorted(set(overrides) - set(self.field_names()))
        if unknown:
            raise ValueError(f"unknown house option(s) {unknown}; valid: {', '.join(self.field_names())}")
        merged = asdict(self)
        merged.update({k: float(v) for k, v in overrides.items()})
        return HouseConfig(**merged)

    @property
    def length_m(self) -> float:
        """East-west length of the box."""
        return math.sqrt(self.floor_area_m2 * self.aspect_ratio)

    @property
    def depth_m(self) -> float:
        """North-south depth of the box."""
        return math.sqrt(self.floor_area_m2 / self.aspect_ratio)


def _material(
    thickness_m: float, conductivity: float, density: float, specific_heat: float, **kw: Any
) -> dict:
    return {
        "roughness": kw.pop("roughness", "MediumRough"),
        "thickness": thickness_m,
        "conductivity": conductivity,
        "density": density,
        "specific_heat": specific_heat,
        **kw,
    }


def _insulation(r_m2k_w: float, conductivity: float = 0.045) -> dict:
    # Batt/board insulation with its thickness from R: keeps a little mass, unlike Material:NoMass.
    return _material(max(r_m2k_w, 0.01) * conductivity, conductivity, 16.0, 1000.0)


def _vertices(points: list[tuple[float, float, float]]) -> list[dict]:
    return [
        {"vertex_x_coordinate": x, "vertex_y_coordinate": y, "vertex_z_coordinate": z} for x, y, z in points
    ]


def _walls_and_windows(house: HouseConfig) -> tuple[dict, dict]:
    """Return (BuildingSurface:Detailed walls/roof/floor, FenestrationSurface:Detailed windows)."""
    L, W, H = house.length_m, house.depth_m, house.ceiling_height_m
    # Vertices counter-clockwise from the upper-left corner, seen from outside.
    walls: dict[str, list[tuple[float, float, float]]] = {
        "South": [(0, 0, H), (0, 0, 0), (L, 0, 0), (L, 0, H)],
        "East": [(L, 0, H), (L, 0, 0), (L, W, 0), (L, W, H)],
        "North": [(L, W, H), (L, W, 0), (0, W, 0), (0, W, H)],
        "West": [(0, W, H), (0, W, 0), (0, 0, 0), (0, 0, H)],
    }
    surfaces: dict[str, dict] = {}
    windows: dict[str, dict] = {}
    gross_wall = 2 * (L + W) * H
    wwr = house.window_area_m2 / gross_wall
    sill, win_h = 0.9, min(1.2, H - 1.1)
    for facade, pts in walls.items():
        name = f"{facade} Wall"
        surfaces[name] = {
            "surface_type": "Wall",
            "construction_name": "Exterior Wall",
            "zone_name": ZONE_NAME,
            "outside_boundary_condition": "Outdoors",
            "sun_exposure": "SunExposed",
            "wind_exposure": "WindExposed",
            "vertices": _vertices(pts),
        }
        if wwr <= 0:
            continue
        (x1, y1, _), (x2, y2, _) = pts[1], pts[2]  # lower-left, lower-right
        wall_len = math.hypot(x2 - x1, y2 - y1)
        win_w = wwr * wall_len * H / win_h  # one band window of height win_h per facade
        if win_w > wall_len - 0.2:
            raise ValueError(
                f"window_area_m2={house.window_area_m2} does not fit in 1.2 m high bands on the walls"
            )
        a = (wall_len - win_w) / 2 / wall_len  # window spans [a, 1 - a] along the wall
        ll = (x1 + (x2 - x1) * a, y1 + (y2 - y1) * a)
        lr = (x1 + (x2 - x1) * (1 - a), y1 + (y2 - y1) * (1 - a))
        win_pts = [
            (ll[0], ll[1], sill + win_h),
            (ll[0], ll[1], sill),
            (lr[0], lr[1], sill),
            (lr[0], lr[1], sill + win_h),
        ]
        win = {
            "surface_type": "Window",
            "construction_name": "Window",
            "building_surface_name": name,
            "number_of_vertices": 4,
        }
        for i, (x, y, z) in enumerate(win_pts, start=1):
            win[f"vertex_{i}_x_coordinate"] = x
            win[f"vertex_{i}_y_coordinate"] = y
            win[f"vertex_{i}_z_coordinate"] = z
        windows[f"{facade} Window"] = win
    surfaces["Roof"] = {
        "surface_type": "Roof",
        "construction_name": "Roof",
        "zone_name": ZONE_NAME,
        "outside_boundary_condition": "Outdoors",
        "sun_exposure": "SunExposed",
        "wind_exposure": "WindExposed",
        "vertices": _vertices([(0, W, H), (0, 0, H), (L, 0, H), (L, W, H)]),
    }
    surfaces["Slab"] = {
        "surface_type": "Floor",
        "construction_name": "Slab on Grade",
        "zone_name": ZONE_NAME,
        "outside_boundary_condition": "Ground",
        "sun_exposure": "NoSun",
        "wind_exposure": "NoWind",
        "vertices": _vertices([(0, 0, 0), (0, W, 0), (L, W, 0), (L, 0, 0)]),
    }
    return surfaces, windows


def wall_u_value(house: HouseConfig) -> float:
    """Return the exterior wall's U-value in W/(m2 K), films included."""
    r = _FILM_R_WALL + 0.012 / 0.11 + 0.0127 / 0.12 + house.wall_insulation_r_m2k_w + 0.0127 / 0.16
    return 1.0 / r


def roof_u_value(house: HouseConfig) -> float:
    """Return the roof's U-value in W/(m2 K), films included."""
    r = _FILM_R_ROOF + 0.006 / 0.04 + 0.019 / 0.12 + house.roof_insulation_r_m2k_w + 0.0127 / 0.16
    return 1.0 / r


def _ground_temps(weather: WeatherFile, house: HouseConfig) -> dict:
    # The EPW's 0.5 m undisturbed-soil temperatures, clamped to the 15-25 C that EnergyPlus recommends
    # for the soil under a conditioned slab (it warns outside that range).
    monthly = weather.shallow_ground_temp_c or (18.0,) * 12
    monthly = tuple(min(25.0, max(15.0, t)) for t in monthly)
    months = (
        "january", "february", "march", "april", "may", "june",
        "july", "august", "september", "october", "november", "december",
    )  # fmt: skip
    return {
        f"{m}_ground_temperature": round(t + house.ground_temp_offset_c, 2)
        for m, t in zip(months, monthly, strict=False)
    }


def build_epjson(
    *,
    house: HouseConfig,
    weather: WeatherFile,
    start: date,
    end: date,
    timesteps_per_hour: int = 4,
    design_day: bool = False,
) -> dict[str, Any]:
    """Return the epJSON model of the house for the run period start..end (both inclusive).

    design_day=True adds the EPW's summer cooling design day as a sizing period that
    EnergyPlus simulates before the run period (the bridge must skip those steps).
    """
    loc = weather.location
    surfaces, windows = _walls_and_windows(house)
    model: dict[str, Any] = {
        "Version": {"Version 1": {"version_identifier": "25.2"}},
        "SimulationControl": {
            "SimulationControl 1": {
                "do_zone_sizing_calculation": "No",
                "do_system_sizing_calculation": "No",
                "do_plant_sizing_calculation": "No",
                "run_simulation_for_sizing_periods": "Yes" if design_day else "No",
                "run_simulation_for_weather_file_run_periods": "Yes",
            }
        },
        "Building": {
            "Virtual House": {
                "north_axis": house.north_axis_deg,
                "terrain": "Suburbs",
                "solar_distribution": "FullExterior",
                "maximum_number_of_warmup_days": 25,
                "minimum_number_of_warmup_days": 6,
            }
        },
        "Timestep": {"Timestep 1": {"number_of_timesteps_per_hour": timesteps_per_hour}},
        "Site:Location": {
            f"{loc.city} {loc.region}": {
                "latitude": loc.latitude_deg,
                "longitude": loc.longitude_deg,
                "time_zone": loc.utc_offset_h,
                "elevation": loc.elevation_m,
            }
        },
        "RunPeriod": {
            "Run Period": {
                "begin_month": start.month,
                "begin_day_of_month": start.day,
                "begin_year": start.year,
                "end_month": end.month,
                "end_day_of_month": end.day,
                "end_year": end.year,
                "use_weather_file_holidays_and_special_days": "No",
                "use_weather_file_daylight_saving_period": "No",
                "apply_weekend_holiday_rule": "No",
                "use_weather_file_rain_indicators": "Yes",
                "use_weather_file_snow_indicators": "Yes",
            }
        },
        "GlobalGeometryRules": {
            "GlobalGeometryRules 1": {
                "starting_vertex_position": "UpperLeftCorner",
                "vertex_entry_direction": "Counterclockwise",
                "coordinate_system": "Relative",
            }
        },
        "Site:GroundTemperature:BuildingSurface": {"Ground 1": _ground_temps(weather, house)},
        "Material": {
            "Wood Siding": _material(
                0.012, 0.11, 544.0, 1210.0, solar_absorptance=house.wall_solar_absorptance
            ),
            "OSB Sheathing": _material(0.0127, 0.12, 650.0, 1210.0),
            "Wall Insulation": _insulation(house.wall_insulation_r_m2k_w),
            "Gypsum Board": _material(0.0127, 0.16, 800.0, 1090.0, roughness="Smooth"),
            "Asphalt Shingles": _material(
                0.006,
                0.04,
                1120.0,
                1260.0,
                roughness="VeryRough",
                solar_absorptance=house.roof_solar_absorptance,
            ),
            "Roof Plywood": _material(0.019, 0.12, 544.0, 1210.0),
            "Roof Insulation": _insulation(house.roof_insulation_r_m2k_w),
            "Soil": _material(0.3, 1.2, 1800.0, 840.0, roughness="Rough"),
            "Slab Insulation": _insulation(house.slab_insulation_r_m2k_w, conductivity=0.029),
            "Concrete Slab": _material(0.1, 1.31, 2240.0, 836.0),
            "Furniture Wood": _material(0.02, 0.15, 600.0, 1630.0, roughness="Smooth"),
        },
        "Material:NoMass": {
            "Carpet": {"roughness": "VeryRough", "thermal_resistance": 0.2},
        },
        "WindowMaterial:SimpleGlazingSystem": {
            "Double Low-e Glazing": {
                "u_factor": house.window_u_w_m2k,
                "solar_heat_gain_coefficient": house.window_shgc,
                "visible_transmittance": 0.5,
            }
        },
        "Construction": {
            "Exterior Wall": {
                "outside_layer": "Wood Siding",
                "layer_2": "OSB Sheathing",
                "layer_3": "Wall Insulation",
                "layer_4": "Gypsum Board",
            },
            "Roof": {
                "outside_layer": "Asphalt Shingles",
                "layer_2": "Roof Plywood",
                "layer_3": "Roof Insulation",
                "layer_4": "Gypsum Board",
            },
            "Slab on Grade": {
                "outside_layer": "Soil",
                "layer_2": "Slab Insulation",
                "layer_3": "Concrete Slab",
                "layer_4": "Carpet",
            },
            "Window": {"outside_layer": "Double Low-e Glazing"},
            "Internal Mass": {"outside_layer": "Gypsum Board", "layer_2": "Furniture Wood"},
        },
        "Zone": {
            ZONE_NAME: {
                "ceiling_height": house.ceiling_height_m,
                "volume": house.floor_area_m2 * house.ceiling_height_m,
                "floor_area": house.floor_area_m2,
            }
        },
        "BuildingSurface:Detailed": surfaces,
        "FenestrationSurface:Detailed": windows,
        "InternalMass": {
            "Partitions and Furniture": {
                "construction_name": "Internal Mass",
                "zone_or_zonelist_name": ZONE_NAME,
                "surface_area": house.internal_mass_area_m2,
            }
        },
        "ScheduleTypeLimits": {
            "Fraction": {"lower_limit_value": 0.0, "upper_limit_value": 1.0, "numeric_type": "Continuous"},
            "Any Number": {},
        },
        "Schedule:Constant": {
            OCCUPANCY_SCHEDULE: {"schedule_type_limits_name": "Fraction", "hourly_value": 1.0},
            "Always On": {"schedule_type_limits_name": "Fraction", "hourly_value": 1.0},
            "Always Off": {"schedule_type_limits_name": "Fraction", "hourly_value": 0.0},
            "Activity Level": {
                "schedule_type_limits_name": "Any Number",
                "hourly_value": house.activity_w_per_person,
            },
        },
        "People": {
            "Occupants": {
                "zone_or_zonelist_or_space_or_spacelist_name": ZONE_NAME,
                "number_of_people_schedule_name": OCCUPANCY_SCHEDULE,
                "number_of_people_calculation_method": "People",
                "number_of_people": house.occupants,
                "fraction_radiant": 0.3,
                "sensible_heat_fraction": "Autocalculate",
                "activity_level_schedule_name": "Activity Level",
            }
        },
        "Lights": {
            "Lights": {
                "zone_or_zonelist_or_space_or_spacelist_name": ZONE_NAME,
                "schedule_name": OCCUPANCY_SCHEDULE,
                "design_level_calculation_method": "Watts/Area",
                "watts_per_floor_area": house.lights_w_m2,
                "fraction_radiant": 0.6,
                "fraction_visible": 0.2,
            }
        },
        "ElectricEquipment": {
            "Plugs": {
                "zone_or_zonelist_or_space_or_spacelist_name": ZONE_NAME,
                "schedule_name": OCCUPANCY_SCHEDULE,
                "design_level_calculation_method": "Watts/Area",
                "watts_per_floor_area": house.plugs_w_m2,
                "fraction_radiant": 0.5,
            },
            "Standby Plugs": {
                "zone_or_zonelist_or_space_or_spacelist_name": ZONE_NAME,
                "schedule_name": "Always On",
                "design_level_calculation_method": "EquipmentLevel",
                "design_level": house.standby_plugs_w,
                "fraction_radiant": 0.3,
            },
        },
        "ZoneInfiltration:DesignFlowRate": {
            "Infiltration": {
                "zone_or_zonelist_or_space_or_spacelist_name": ZONE_NAME,
                "schedule_name": "Always On",
                "design_flow_rate_calculation_method": "AirChanges/Hour",
                "air_changes_per_hour": house.infiltration_ach,
                "constant_term_coefficient": 1.0,
                "temperature_term_coefficient": 0.0,
                "velocity_term_coefficient": 0.0,
                "velocity_squared_term_coefficient": 0.0,
            }
        },
        "ZoneHVAC:IdealLoadsAirSystem": {
            IDEAL_LOADS_NAME: {
                "zone_supply_air_node_name": "House Supply Inlet",
                "maximum_heating_supply_air_temperature": 50.0,
                "minimum_cooling_supply_air_temperature": SUPPLY_AIR_TEMP_C,
                "maximum_heating_supply_air_humidity_ratio": 0.0156,
                "minimum_cooling_supply_air_humidity_ratio": SUPPLY_HUMIDITY_RATIO,
                "heating_limit": "LimitCapacity",
                "maximum_sensible_heating_capacity": 0.0,
                "cooling_limit": "LimitFlowRate",
                "maximum_cooling_air_flow_rate": MAX_AIRFLOW_M3S,
                "heating_availability_schedule_name": "Always Off",
                "dehumidification_control_type": "ConstantSupplyHumidityRatio",
                "humidification_control_type": "None",
            }
        },
        "ZoneHVAC:EquipmentList": {
            "House Equipment": {
                "load_distribution_scheme": "SequentialLoad",
                "equipment": [
                    {
                        "zone_equipment_object_type": "ZoneHVAC:IdealLoadsAirSystem",
                        "zone_equipment_name": IDEAL_LOADS_NAME,
                        "zone_equipment_cooling_sequence": 1,
                        "zone_equipment_heating_or_no_load_sequence": 1,
                    }
                ],
            }
        },
        "ZoneHVAC:EquipmentConnections": {
            "House Connections": {
                "zone_name": ZONE_NAME,
                "zone_conditioning_equipment_list_name": "House Equipment",
                "zone_air_inlet_node_or_nodelist_name": "House Supply Inlet",
                "zone_air_node_name": "House Air Node",
                # The ideal loads system recirculates from the return node (fatal in InitPurchasedAir without one).
                "zone_return_air_node_or_nodelist_name": "House Return Outlet",
            }
        },
        # Constructions and surfaces in the .eio: the tests read them back to check that every
        # object took effect (EnergyPlus ignores misspelt epJSON fields silently).
        "Output:Constructions": {"Output:Constructions 1": {"details_type_1": "Constructions"}},
        "Output:Surfaces:List": {"Output:Surfaces:List 1": {"report_type": "Details"}},
        "OutputControl:Files": {
            "OutputControl:Files 1": {
                "output_csv": "No",
                "output_mtr": "No",
                "output_eso": "No",
                "output_eio": "Yes",
                "output_tabular": "No",
                "output_sqlite": "No",
                "output_json": "No",
                "output_audit": "No",
                "output_zone_sizing": "No",
                "output_system_sizing": "No",
                "output_dxf": "No",
                "output_bnd": "No",
                "output_rdd": "No",
                "output_mdd": "No",
                "output_mtd": "No",
                "output_end": "No",
                "output_shd": "No",
                "output_dfs": "No",
                "output_glhe": "No",
                "output_delightin": "No",
                "output_delighteldmp": "No",
                "output_delightdfdmp": "No",
                "output_edd": "No",
                "output_dbg": "No",
                "output_perflog": "No",
                "output_sln": "No",
                "output_sci": "No",
                "output_wrl": "No",
                "output_screen": "No",
                "output_extshd": "No",
                "output_tarcog": "No",
            }
        },
    }
    if design_day:
        model["SizingPeriod:DesignDay"] = {"Summer Design Day": _design_day(weather)}
    return model


def _design_day(weather: WeatherFile) -> dict:
    dd = weather.cooling_design_day
    month, db, rng, wb = (
        (dd.month, dd.dry_bulb_c, dd.daily_range_c, dd.coincident_wet_bulb_c) if dd else (7, 32.0, 12.0, 18.0)
    )
    pressure = 101325.0 * (1 - 2.25577e-5 * weather.location.elevation_m) ** 5.2559
    return {
        "month": month,
        "day_of_month": 21,
        "day_type": "SummerDesignDay",
        "maximum_dry_bulb_temperature": db,
        "daily_dry_bulb_temperature_range": rng,
        "humidity_condition_type": "WetBulb",
        "wetbulb_or_dewpoint_at_maximum_dry_bulb": wb,
        "barometric_pressure": round(pressure),
        "wind_speed": 4.0,
        "wind_direction": 230.0,
        "solar_model_indicator": "ASHRAEClearSky",
        "sky_clearness": 1.0,
    }
