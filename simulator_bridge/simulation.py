"""What a testbed run takes and what it gives: SimulationConfig, StepRecord, SimulationResult.

Their own module so that the engine (which runs a configuration) and the outputs (which write a
result) both import them without importing each other.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import date, datetime
from pathlib import Path
from typing import Any

from .building import MAX_AIRFLOW_M3S, HouseConfig
from .controllers import PI_KI_M3S_PER_KH, PI_KP_M3S_PER_K, Controller
from .weather import WeatherFile, resolve_weather


@dataclass
class SimulationConfig:
    """Everything one run needs; `validate()` raises ValueError with a message for the CLI."""

    out_dir: Path | None = None  # readings.csv, kpis.json, decisions.csv, plot, eplus/; None = no files
    controller: str = "baseline"  # baseline | service | bacnet | constant | thermostat | pi (controllers.CONTROLLERS)
    start: date = date(2017, 6, 1)  # first simulated day
    end: date = date(2017, 8, 31)  # last simulated day, inclusive
    seed: int = 0  # occupancy draws
    weather: str = "usa_co_denver"  # bundled weather name or a path to an .epw file
    house: HouseConfig = field(default_factory=HouseConfig)
    occupied_setpoint_c: float = 24.0
    unoccupied_setpoint_c: float = 32.0
    deadband_c: float = 0.5  # baseline on-off band, centred on the setpoint
    airflow_m3s: float = 0.08  # constant controller
    setpoint_c: float = 24.0  # thermostat / pi controllers: their constant setpoint, all day
    kp_m3s_per_k: float = PI_KP_M3S_PER_K  # pi controller, proportional gain
    ki_m3s_per_kh: float = PI_KI_M3S_PER_KH  # pi controller, integral gain
    service_url: str | None = None
    building_id: str | None = None
    token: str | None = None
    timeout_s: float = 2.0  # per HTTP request; past it the step falls back to the local baseline
    batch_size: int = 1000  # readings per POST
    flush_timeout_s: float = 60.0  # at the end: retry unsent readings with backoff this long, then spool them
    spool_path: Path | None = None  # unsent readings file; None = out_dir/unsent_readings.jsonl (no out_dir: none)
    wait_for_training: bool = False  # pause while a training run the service reports is queued/running
    training_wait_max_s: float = 3600.0  # give up waiting for one training run after this long
    plot_day: date | None = None  # day of the Figure-11-style plot; None = the middle day of the run
    design_day: bool = False  # also simulate the EPW cooling design day before the run (never recorded)
    progress: Callable[[dict[str, Any]], None] | None = None  # called once per simulated day
    progress_message: Callable[[str], None] | None = None  # human-readable events (training waits)
    controller_instance: Controller | None = None  # overrides `controller` (tests, embedding)
    bacnet_address: str | None = None  # bacnet controller: the device's BACnet/IP address (IP[/prefix]:port)
    bacnet_device_instance: int = 599
    bacnet_step_timeout_s: float = 10.0  # an interval runs after this long without the gateway's acknowledgement
    bacnet_pause_at: tuple[datetime, ...] = ()  # hold the simulation before these interval starts

    def validate(self) -> None:
        """Raise ValueError if the configuration cannot run."""
        resolve_weather(self.weather)  # lists valid names
        if self.end < self.start:
            raise ValueError(f"end {self.end} is before start {self.start}")
        if (self.end - self.start).days >= 366:
            raise ValueError("the run period must be at most one year")
        if self.controller_instance is None:
            from . import bacnet_device, service_client  # noqa: F401  (register "bacnet" and "service")
            from .controllers import CONTROLLERS

            if self.controller not in CONTROLLERS:
                raise ValueError(
                    f"unknown controller {self.controller!r}; valid: {', '.join(sorted(CONTROLLERS))}"
                )
            if self.controller == "service":
                missing = [n for n in ("service_url", "building_id", "token") if not getattr(self, n)]
                if missing:
                    flags = ", ".join("--" + n.replace("_", "-") for n in missing)
                    raise ValueError(f"the service controller needs {flags}")
            if self.controller == "bacnet" and not self.bacnet_address:
                raise ValueError("the bacnet controller needs --bacnet-address IP:PORT")
        if self.bacnet_step_timeout_s <= 0:
            raise ValueError("the BACnet step timeout must be positive")
        if not 0 <= self.bacnet_device_instance < 4194303:
            raise ValueError("the BACnet device instance must be within 0..4194302")
        if not 1 <= self.batch_size <= 1000:
            raise ValueError("batch size must be within 1..1000")
        if self.timeout_s <= 0:
            raise ValueError("timeout must be positive")
        if not 0.0 <= self.flush_timeout_s < float("inf"):
            raise ValueError("flush timeout must be >= 0 s")
        if not 0.0 <= self.airflow_m3s <= MAX_AIRFLOW_M3S:
            raise ValueError(f"airflow must be within [0, {MAX_AIRFLOW_M3S}] m3/s")
        if self.deadband_c < 0:
            raise ValueError("deadband must be >= 0")
        if self.kp_m3s_per_k < 0 or self.ki_m3s_per_kh < 0:
            raise ValueError("PI gains --kp and --ki must be >= 0")
        if not 10.0 <= self.setpoint_c <= 35.0:
            raise ValueError("setpoint must be within [10, 35] C")
        if self.plot_day is not None and not self.start <= self.plot_day <= self.end:
            raise ValueError(f"plot day {self.plot_day} is outside {self.start}..{self.end}")

    def resolved_spool_path(self) -> Path | None:
        """Return the file for unsent readings: `spool_path`, else `out_dir/unsent_readings.jsonl`, else None."""
        from gateway.spool import SPOOL_NAME

        if self.spool_path is not None:
            return Path(self.spool_path)
        return None if self.out_dir is None else Path(self.out_dir) / SPOOL_NAME


@dataclass
class StepRecord:
    """Who decided one recorded interval (decisions.csv)."""

    interval_start: str  # ISO 8601; the reading of this interval has timestamp interval_start + 15 min
    source: str
    setpoint_c: float
    occupied: bool
    zone_temp_start_c: float
    supply_airflow_command_m3s: float
    latency_ms: float | None
    reason: str
    predicted_zone_temp_c: tuple[float | None, ...] = ()  # Decision.predicted_zone_temp_c
    planned_power_w: float | None = None


@dataclass
class SimulationResult:
    """What a run produced."""

    config: SimulationConfig
    readings: list[dict[str, Any]]  # READING_COLUMNS; timestamp ISO 8601 with the EPW's offset
    steps: list[StepRecord]
    controller_counts: dict[str, int]
    skipped_steps: dict[str, int]  # warmup / design-day steps (controlled by the baseline, not recorded)
    wall_time_s: float
    eplus_wall_time_s: float
    kpis: dict[str, Any]
    service_stats: dict[str, Any] | None
    weather: WeatherFile
    files: dict[str, str] = field(default_factory=dict)
