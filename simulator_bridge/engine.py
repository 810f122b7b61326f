"""One EnergyPlus run of the virtual house through the pyenergyplus runtime API.

Timing (TESTBED.md):
- control point: `callback_begin_zone_timestep_after_init_heat_balance`; the
  weather there is the step's, the zone temperature the end of the previous
  step; occupancy and airflow set there apply to the step. The interval start
  is `hour() + (zone_time_step_number() - 1) * zone_time_step()`
  (`current_time()` is off by up to 8 min when the system step is subdivided);
- delivered cooling: the sensible rate integrated over the system substeps
  (`callback_end_system_timestep_after_hvac_reporting`) divided by the zone step;
- the step is recorded in `callback_end_zone_timestep_after_zone_reporting`;
- warmup (`warmup_flag()`) and sizing/design days (`kind_of_sim() != 3`) are
  run with the local baseline and never recorded.

EnergyPlus prints and swallows exceptions raised in callbacks; every callback
here catches, stops the simulation and the exception is re-raised after the run.
One run per state; `clear_callbacks()` is process-wide, so never run two
simulations at once in one process (threads are not safe: use processes).
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections import Counter
from collections.abc import Callable
from datetime import date, datetime, timedelta
from pathlib import Path
from typing import Any

from .building import (
    IDEAL_LOADS_NAME,
    MAX_AIRFLOW_M3S,
    OCCUPANCY_SCHEDULE,
    SUPPLY_AIR_TEMP_C,
    ZONE_NAME,
    build_epjson,
)
from .controllers import (
    BaselineController,
    Controller,
    Decision,
    StepContext,
    make_controller,
)
from .occupancy import OccupancySchedule
from .outputs import READING_COLUMNS, write_outputs  # noqa: F401  (READING_COLUMNS re-exported: the CSV columns)
from .simulation import SimulationConfig, SimulationResult, StepRecord
from .weather import WeatherFile, read_epw, resolve_weather

__all__ = ["READING_COLUMNS", "SimulationConfig", "SimulationResult", "StepRecord", "run_simulation",
           "standard_air_density"]

logger = logging.getLogger(__name__)

STEP = timedelta(minutes=15)
KIND_RUN_PERIOD_WEATHER = 3  # kind_of_sim(): 1 design day, 2 run period design, 3 weather-file run period

_SENSORS = {
    # name: (variable, key)
    "outdoor": ("Site Outdoor Air Drybulb Temperature", "Environment"),
    "dni": ("Site Direct Solar Radiation Rate per Area", "Environment"),
    "dhi": ("Site Diffuse Solar Radiation Rate per Area", "Environment"),
    "altitude": ("Site Solar Altitude Angle", "Environment"),
    "zone_temp": ("Zone Mean Air Temperature", ZONE_NAME),
    "cool_rate": ("Zone Ideal Loads Zone Sensible Cooling Rate", IDEAL_LOADS_NAME),
    "heat_rate": ("Zone Ideal Loads Zone Sensible Heating Rate", IDEAL_LOADS_NAME),
    "supply_flow": ("Zone Ideal Loads Supply Air Standard Density Volume Flow Rate", IDEAL_LOADS_NAME),
}
_ACTUATORS = {
    "mass_flow": ("Ideal Loads Air System", "Air Mass Flow Rate", IDEAL_LOADS_NAME),  # kg/s
    "supply_temp": ("Ideal Loads Air System", "Air Temperature", IDEAL_LOADS_NAME),  # C
    # The schedule drives People, Lights and Plugs; People's own "Number of People" actuator
    # bypasses the schedule (TESTBED.md).
    "occupancy": ("Schedule:Constant", "Schedule Value", OCCUPANCY_SCHEDULE),
}


def standard_air_density(elevation_m: float) -> float:
    """Return EnergyPlus's StdRhoAir (kg/m3) at a site elevation: volume flow <-> mass flow."""
    p_std = 101325.0 * (1.0 - 2.25577e-5 * elevation_m) ** 5.2559
    return p_std / (287.0 * 293.15 * (1.0 + 1.6077687e-5))


class _Run:
    """State of one run, shared by the callbacks."""

    def __init__(self, api: Any, cfg: SimulationConfig, weather: WeatherFile, controller: Controller) -> None:
        self.api = api
        self.ex = api.exchange
        self.cfg = cfg
        self.weather = weather
        self.tz = weather.location.tzinfo
        self.rho = standard_air_density(weather.location.elevation_m)
        self.controller = controller
        self.baseline = BaselineController(cfg.deadband_c)
        self.schedule = OccupancySchedule(
            cfg.seed,
            occupied_setpoint_c=cfg.occupied_setpoint_c,
            unoccupied_setpoint_c=cfg.unoccupied_setpoint_c,
        )
        self.handles: dict[str, int] = {}
        self.error: BaseException | None = None
        self.readings: list[dict[str, Any]] = []
        self.steps: list[StepRecord] = []
        self.counts: Counter[str] = Counter()
        self.skipped: Counter[str] = Counter()
        self.airflow = 0.0  # applied in the current interval, m3/s
        self.interval_start: datetime | None = None
        self.recording = False
        self.occupied = False
        self.cool_j_per_s_h = 0.0  # sum of rate * system step (W h), reset each zone step
        self.heat_j_per_s_h = 0.0
        self.flow_m3s_h = 0.0
        self.sys_hours = 0.0
        self.last_day: date | None = None

    # -- helpers ---------------------------------------------------------------------
    def _guard(self, fn: Callable[[Any], None]) -> Callable[[Any], None]:
        def wrapped(state: Any) -> None:
            if self.error is not None:
                return
            try:
                fn(state)
            except BaseException as exc:  # noqa: BLE001 - EnergyPlus would swallow it
                self.error = exc
                self.api.runtime.stop_simulation(state)

        return wrapped

    def _init_handles(self, state: Any) -> None:
        for name, (var, key) in _SENSORS.items():
            self.handles[name] = self.ex.get_variable_handle(state, var, key)
        for name, (ctype, control, key) in _ACTUATORS.items():
            self.handles[name] = self.ex.get_actuator_handle(state, ctype, control, key)
        bad = [n for n, h in self.handles.items() if h < 0]
        if bad:
            raise RuntimeError(f"EnergyPlus handles not found (-1): {bad}")

    def _interval_start(self, state: Any) -> datetime:
        ex = self.ex
        year = (
            ex.calendar_year(state)
            if ex.kind_of_sim(state) == KIND_RUN_PERIOD_WEATHER
            else self.cfg.start.year
        )
        day = datetime(year, ex.month(state), ex.day_of_month(state), tzinfo=self.tz)
        minutes = round(
            (ex.hour(state) + (ex.zone_time_step_number(state) - 1) * ex.zone_time_step(state)) * 60
        )
        return day + timedelta(minutes=minutes)

    # -- callbacks -------------------------------------------------------------------
    def begin_zone_step(self, state: Any) -> None:
        ex = self.ex
        if not self.handles:
            if not ex.api_data_fully_ready(state):
                return
            self._init_handles(state)
        h = self.handles
        start = self._interval_start(state)
        recording = not ex.warmup_flag(state) and ex.kind_of_sim(state) == KIND_RUN_PERIOD_WEATHER
        occupied = self.schedule.occupied(start)
        ctx = StepContext(
            interval_start=start,
            zone_temp_c=ex.get_variable_value(state, h["zone_temp"]),
            setpoint_c=self.cfg.occupied_setpoint_c if occupied else self.cfg.unoccupied_setpoint_c,
            occupied=occupied,
            previous_airflow_m3s=self.airflow,
        )
        decision: Decision = self.controller.decide(ctx) if recording else self.baseline.decide(ctx)
        airflow = min(MAX_AIRFLOW_M3S, max(0.0, decision.supply_airflow_m3s))
        ex.set_actuator_value(state, h["occupancy"], 1.0 if occupied else 0.0)
        ex.set_actuator_value(state, h["supply_temp"], SUPPLY_AIR_TEMP_C)
        ex.set_actuator_value(state, h["mass_flow"], airflow * self.rho)
        self.airflow = airflow
        self.interval_start = start
        self.recording = recording
        self.occupied = occupied
        self.cool_j_per_s_h = self.heat_j_per_s_h = self.flow_m3s_h = self.sys_hours = 0.0
        if recording:
            self.counts[decision.source] += 1
            self.steps.append(
                StepRecord(
                    interval_start=start.isoformat(),
                    source=decision.source,
                    setpoint_c=decision.setpoint_c,
                    occupied=occupied,
                    zone_temp_start_c=ctx.zone_temp_c,
                    supply_airflow_command_m3s=airflow,
                    latency_ms=decision.latency_ms,
                    reason=decision.reason,
                    predicted_zone_temp_c=decision.predicted_zone_temp_c,
                    planned_power_w=decision.planned_power_w,
                )
            )
        else:
            self.skipped["warmup" if ex.warmup_flag(state) else "design_day"] += 1

    def end_system_step(self, state: Any) -> None:
        if self.interval_start is None:
            return
        ex, h = self.ex, self.handles
        dt_h = ex.system_time_step(state)
        self.cool_j_per_s_h += ex.get_variable_value(state, h["cool_rate"]) * dt_h
        self.heat_j_per_s_h += ex.get_variable_value(state, h["heat_rate"]) * dt_h
        self.flow_m3s_h += ex.get_variable_value(state, h["supply_flow"]) * dt_h
        self.sys_hours += dt_h

    def end_zone_step(self, state: Any) -> None:
        if not self.recording or self.interval_start is None:
            return
        ex, h = self.ex, self.handles
        zone_dt_h = ex.zone_time_step(state)
        altitude = math.radians(ex.get_variable_value(state, h["altitude"]))
        ghi = ex.get_variable_value(state, h["dhi"]) + ex.get_variable_value(state, h["dni"]) * max(
            0.0, math.sin(altitude)
        )
        end = self.interval_start + STEP
        reading = {
            "timestamp": end.isoformat(),
            "zone_temp_c": round(ex.get_variable_value(state, h["zone_temp"]), 4),
            "outdoor_temp_c": round(ex.get_variable_value(state, h["outdoor"]), 3),
            "solar_w_m2": round(ghi, 2),
            "occupancy": 1.0 if self.occupied else 0.0,
            # + heating, - cooling (DESIGN.md); mean over the system substeps of this zone step
            "hvac_power_w": round((self.heat_j_per_s_h - self.cool_j_per_s_h) / zone_dt_h, 2),
            "supply_airflow_m3s": round(self.flow_m3s_h / zone_dt_h, 5),
        }
        self.readings.append(reading)
        self.controller.on_reading(reading)
        day = self.interval_start.date()
        if day != self.last_day:
            if self.last_day is not None and self.cfg.progress is not None:
                self.cfg.progress(
                    {"day": self.last_day, "steps": len(self.readings), "counts": dict(self.counts)}
                )
            self.last_day = day


def run_simulation(config: SimulationConfig) -> SimulationResult:
    """Run EnergyPlus for config's period with config's controller; write outputs if out_dir is set.

    Raises the controller's exception (after stopping EnergyPlus) if one was raised in a
    callback, and RuntimeError if EnergyPlus itself fails.
    """
    from pyenergyplus.api import EnergyPlusAPI

    from . import bacnet_device, service_client  # noqa: F401  (register the "bacnet" and "service" controllers)
    from .kpis import compute_kpis

    t_wall = time.perf_counter()
    config.validate()
    weather = read_epw(resolve_weather(config.weather))
    controller = config.controller_instance or make_controller(config.controller, config)

    out_dir = Path(config.out_dir) if config.out_dir is not None else None
    if out_dir is None:
        import tempfile

        tmp = tempfile.TemporaryDirectory(prefix="modnn-bridge-")
        eplus_dir = Path(tmp.name)
    else:
        tmp = None
        eplus_dir = out_dir / "eplus"
    eplus_dir.mkdir(parents=True, exist_ok=True)
    model_path = eplus_dir / "house.epJSON"
    model = build_epjson(
        house=config.house, weather=weather, start=config.start, end=config.end, design_day=config.design_day
    )
    model_path.write_text(json.dumps(model, indent=1))

    api = EnergyPlusAPI()
    run = _Run(api, config, weather, controller)
    state = api.state_manager.new_state()
    try:
        api.runtime.set_console_output_status(state, False)
        for var, key in _SENSORS.values():
            api.exchange.request_variable(state, var, key)
        api.runtime.callback_begin_zone_timestep_after_init_heat_balance(
            state, run._guard(run.begin_zone_step)
        )
        api.runtime.callback_end_system_timestep_after_hvac_reporting(state, run._guard(run.end_system_step))
        api.runtime.callback_end_zone_timestep_after_zone_reporting(state, run._guard(run.end_zone_step))
        t_eplus = time.perf_counter()
        rc = api.runtime.run_energyplus(
            state, ["-d", str(eplus_dir), "-w", str(weather.path), str(model_path)]
        )
        eplus_wall = time.perf_counter() - t_eplus
    finally:
        api.state_manager.delete_state(state)
        api.runtime.clear_callbacks()
        try:
            controller.close()
        except Exception:  # noqa: BLE001 - a failing close must not hide the run's own error
            logger.exception("closing the controller failed")
    if run.error is not None:
        if tmp is not None:
            tmp.cleanup()
        raise run.error
    if rc != 0:
        err = (
            (eplus_dir / "eplusout.err").read_text(errors="replace")
            if (eplus_dir / "eplusout.err").exists()
            else ""
        )
        if tmp is not None:
            tmp.cleanup()
        raise RuntimeError(f"EnergyPlus failed (rc={rc}):\n{_severe_lines(err)}")
    if run.last_day is not None and config.progress is not None:
        config.progress({"day": run.last_day, "steps": len(run.readings), "counts": dict(run.counts)})

    service_stats = controller.stats() if hasattr(controller, "stats") else None
    wall = time.perf_counter() - t_wall
    kpis = compute_kpis(
        run.readings,
        occupied_setpoint_c=config.occupied_setpoint_c,
        unoccupied_setpoint_c=config.unoccupied_setpoint_c,
    )
    kpis["controller"] = (
        config.controller if config.controller_instance is None else type(controller).__name__
    )
    kpis["controller_counts"] = {k: run.counts[k] for k in sorted(run.counts)}
    kpis["skipped_steps"] = dict(run.skipped)
    kpis["wall_time_s"] = round(wall, 3)
    kpis["eplus_run_wall_time_s"] = round(eplus_wall, 3)
    latencies = [s.latency_ms for s in run.steps if s.latency_ms is not None]
    if latencies:
        kpis["controller_ms_per_step_mean"] = round(sum(latencies) / len(latencies), 3)
    if service_stats is not None:
        kpis[getattr(controller, "stats_key", "service")] = service_stats
    result = SimulationResult(
        config=config,
        readings=run.readings,
        steps=run.steps,
        controller_counts=dict(kpis["controller_counts"]),
        skipped_steps=dict(run.skipped),
        wall_time_s=wall,
        eplus_wall_time_s=eplus_wall,
        kpis=kpis,
        service_stats=service_stats,
        weather=weather,
    )
    if out_dir is not None:
        result.files = write_outputs(result, out_dir)
        result.kpis["wall_time_s"] = round(time.perf_counter() - t_wall, 3)
        (out_dir / "kpis.json").write_text(json.dumps(result.kpis, indent=2))
    if tmp is not None:
        tmp.cleanup()
    return result


def _severe_lines(err_text: str) -> str:
    lines = [ln for ln in err_text.splitlines() if "Severe" in ln or "Fatal" in ln or "~~~" in ln]
    return "\n".join(lines[:40]) or err_text[-2000:]
