"""The EnergyPlus run itself: real simulations, one week each."""

from __future__ import annotations

import csv
import json
import statistics
import subprocess
import sys
import textwrap
from datetime import date, datetime, timedelta
from pathlib import Path

import pytest

from simulator_bridge.controllers import SOURCE_CONSTANT, Decision, StepContext
from simulator_bridge.engine import SimulationResult, run_simulation, standard_air_density
from simulator_bridge.occupancy import OccupancySchedule
from simulator_bridge.outputs import READING_COLUMNS

from .conftest import WEEK_START, week_config

STEP = timedelta(minutes=15)


def test_week_has_96_rows_per_day_on_the_15_minute_grid(baseline_week: SimulationResult) -> None:
    rows = baseline_week.readings
    assert len(rows) == 7 * 96
    stamps = [datetime.fromisoformat(r["timestamp"]) for r in rows]
    # Each row is the interval ENDING at its timestamp: the first ends 00:15 on the first day,
    # the last at midnight after the last day; Denver's fixed standard-time offset.
    assert rows[0]["timestamp"] == "2017-07-01T00:15:00-07:00"
    assert rows[-1]["timestamp"] == "2017-07-08T00:00:00-07:00"
    assert all(b - a == STEP for a, b in zip(stamps, stamps[1:], strict=False))
    assert baseline_week.kpis["steps"] == 7 * 96
    assert baseline_week.controller_counts == {"local-baseline": 7 * 96}


def test_warmup_steps_are_run_but_never_recorded(baseline_week: SimulationResult) -> None:
    # EnergyPlus warms up on the first day at least 6 times (minimum_number_of_warmup_days = 6).
    assert baseline_week.skipped_steps["warmup"] >= 6 * 96
    assert baseline_week.skipped_steps["warmup"] % 96 == 0
    assert len(baseline_week.steps) == len(baseline_week.readings) == 7 * 96


def test_design_day_steps_are_never_recorded() -> None:
    result = run_simulation(week_config(design_day=True))
    assert result.skipped_steps.get("design_day", 0) >= 96  # the design day ran (with its own warmup)
    assert len(result.readings) == 7 * 96
    assert result.readings[0]["timestamp"] == "2017-07-01T00:15:00-07:00"
    assert result.readings[-1]["timestamp"] == "2017-07-08T00:00:00-07:00"


def test_output_files(baseline_week: SimulationResult) -> None:
    files = {k: Path(v) for k, v in baseline_week.files.items()}
    with files["readings"].open() as fh:
        reader = csv.reader(fh)
        header = next(reader)
        body = list(reader)
    assert header == list(READING_COLUMNS)
    assert (
        header
        == "timestamp,zone_temp_c,outdoor_temp_c,solar_w_m2,occupancy,hvac_power_w,supply_airflow_m3s".split(
            ","
        )
    )
    assert len(body) == 7 * 96
    kpis = json.loads(files["kpis"].read_text())
    for key in (
        "occupied_violation_ch",
        "occupied_violation_ch_per_day",
        "total_violation_ch",
        "cooling_energy_kwh",
        "peak_cooling_kw",
        "peak_cooling_kw_daily_mean",
        "steps",
        "controller_counts",
        "wall_time_s",
    ):
        assert key in kpis, key
    assert len(kpis["occupied_violation_ch_per_day"]) == 7
    assert files["plot"].name == "day_2017-07-03.png"
    assert files["plot"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with files["decisions"].open() as fh:
        decisions = list(csv.DictReader(fh))
    assert [d["timestamp"] for d in decisions] == [r[0] for r in body]
    assert all(
        datetime.fromisoformat(d["timestamp"]) - datetime.fromisoformat(d["interval_start"]) == STEP
        for d in decisions
    )


def test_occupancy_follows_the_drawn_schedule(baseline_week: SimulationResult) -> None:
    schedule = OccupancySchedule(seed=0)
    for row in baseline_week.readings:
        start = datetime.fromisoformat(row["timestamp"]) - STEP
        assert row["occupancy"] == (1.0 if schedule.occupied(start) else 0.0), row["timestamp"]
    for d in (WEEK_START + timedelta(days=i) for i in range(7)):
        day = schedule.day(d)
        assert 7.0 <= day.departure_h <= 10.0 and 16.0 <= day.arrival_h <= 20.0
    # A different seed draws different days.
    other = OccupancySchedule(seed=1)
    assert [other.day(WEEK_START).departure_h] != [schedule.day(WEEK_START).departure_h]


def test_occupancy_actuator_reaches_energyplus() -> None:
    """People heat: with the HVAC off, an occupied house warms faster than the same house empty."""
    from simulator_bridge.building import HouseConfig

    occupied = run_simulation(week_config(controller="constant", airflow_m3s=0.0))
    empty = run_simulation(
        week_config(
            controller="constant",
            airflow_m3s=0.0,
            house=HouseConfig().with_overrides({"occupants": 0, "lights_w_m2": 0, "plugs_w_m2": 0}),
        )
    )
    t_occ = statistics.fmean(r["zone_temp_c"] for r in occupied.readings)
    t_empty = statistics.fmean(r["zone_temp_c"] for r in empty.readings)
    assert t_occ > t_empty + 0.5


def test_more_airflow_gives_a_cooler_zone(constant_weeks: dict[float, SimulationResult]) -> None:
    means = {q: statistics.fmean(r["zone_temp_c"] for r in res.readings) for q, res in constant_weeks.items()}
    flows = sorted(means)
    assert all(means[a] > means[b] + 0.5 for a, b in zip(flows, flows[1:], strict=False)), means
    # TESTBED.md, July 1-7: 29.3 / 26.7 / 24.9 / 22.4 C; the tuned house is within about a degree.
    for q, expected in {0.0: 29.3, 0.04: 26.7, 0.08: 24.9, 0.16: 22.4}.items():
        assert means[q] == pytest.approx(expected, abs=1.0), (q, means[q])
    for q, res in constant_weeks.items():
        assert all(r["supply_airflow_m3s"] == pytest.approx(q, abs=1e-4) for r in res.readings), q
        assert res.controller_counts == {SOURCE_CONSTANT: 7 * 96}


def test_cooling_power_is_negative_and_matches_the_supply_air(
    constant_weeks: dict[float, SimulationResult],
) -> None:
    res = constant_weeks[0.16]
    rho = standard_air_density(res.weather.location.elevation_m)
    assert rho == pytest.approx(0.97744, abs=1e-4)  # TESTBED.md, Denver at 1726 m
    ratios = []
    previous = None
    for row in res.readings:
        assert row["hvac_power_w"] < 0
        if previous is not None:
            # Sensible power = m cp (T_supply - T_zone), with the zone temperature over the interval.
            t_mean = (previous["zone_temp_c"] + row["zone_temp_c"]) / 2
            ratios.append(-row["hvac_power_w"] / (0.16 * rho * (t_mean - 13.0)))
        previous = row
    assert statistics.fmean(ratios) == pytest.approx(1010, rel=0.02)  # cp of moist air, J/(kg K)
    assert all(r["hvac_power_w"] == 0 for r in constant_weeks[0.0].readings)


def test_readings_are_consistent_with_the_weather_forecast(baseline_week: SimulationResult) -> None:
    """The forecast the bridge posts is built from the same EPW data EnergyPlus interpolates."""
    weather = baseline_week.weather
    t_err, s_err = [], []
    # EnergyPlus interpolates the first hour of a run period from the day's last hour (TESTBED.md),
    # something no forecast from the file can know: skip it.
    for row in baseline_week.readings[4:]:
        end = datetime.fromisoformat(row["timestamp"])
        t_err.append(abs(weather.interval_outdoor_temp_c(end) - row["outdoor_temp_c"]))
        s_err.append(abs(weather.interval_solar_w_m2(end) - row["solar_w_m2"]))
    assert max(t_err) < 0.01
    assert statistics.fmean(s_err) < 6.0
    assert max(s_err) < 50.0


def test_other_climates_take_location_from_the_epw_header() -> None:
    miami = run_simulation(week_config(weather="usa_fl_miami", start=date(2017, 7, 1), end=date(2017, 7, 1)))
    assert miami.readings[0]["timestamp"] == "2017-07-01T00:15:00-05:00"
    assert len(miami.readings) == 96
    assert miami.weather.location.elevation_m < 20
    assert statistics.fmean(r["outdoor_temp_c"] for r in miami.readings) > 25


class Boom(RuntimeError):
    pass


class FailingController:
    """Raises on the 10th decision."""

    def __init__(self) -> None:
        self.calls = 0

    def decide(self, ctx: StepContext) -> Decision:
        self.calls += 1
        if self.calls == 10:
            raise Boom(f"controller exploded at {ctx.interval_start.isoformat()}")
        return Decision(0.0, ctx.setpoint_c, "local-baseline")

    def on_reading(self, reading: dict) -> None:
        pass

    def close(self) -> None:
        pass


def test_a_controller_exception_stops_the_run_and_is_raised() -> None:
    controller = FailingController()
    with pytest.raises(Boom, match="controller exploded at 2017-07-01T02:15:00-07:00"):
        run_simulation(week_config(controller_instance=controller))
    assert controller.calls == 10  # EnergyPlus stopped: no further callbacks reached the controller


def test_a_controller_exception_gives_a_nonzero_exit_with_its_message(tmp_path: Path) -> None:
    script = textwrap.dedent(
        """
        import sys
        from simulator_bridge import controllers, cli

        class Exploding(controllers.ConstantController):
            def decide(self, ctx):
                if ctx.interval_start.hour == 3:
                    raise ValueError("sensor bus on fire")
                return super().decide(ctx)

        controllers.CONTROLLERS["exploding"] = lambda cfg: Exploding(0.05)
        sys.exit(cli.main(sys.argv[1:]))
        """
    )
    proc = subprocess.run(
        [
            sys.executable,
            "-c",
            script,
            "run",
            "--controller",
            "exploding",
            "--out",
            str(tmp_path / "o"),
            "--start",
            "2017-07-01",
            "--end",
            "2017-07-01",
            "--quiet",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 1, proc.stderr
    assert "sensor bus on fire" in proc.stderr
    assert not (tmp_path / "o" / "readings.csv").exists()
