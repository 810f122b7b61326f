"""Pure parts: occupancy draws, the EPW reader and forecasts, the CLI's argument errors, the baseline rule."""

from __future__ import annotations

import subprocess
import sys
from datetime import date, datetime, timedelta, timezone

import pytest

from simulator_bridge import cli
from simulator_bridge.controllers import BaselineController, StepContext
from simulator_bridge.occupancy import OccupancySchedule
from simulator_bridge.weather import bundled_weather_names, read_epw, resolve_weather

DENVER = timezone(timedelta(hours=-7))


def test_occupancy_draws_are_seeded_per_day_and_uniform_in_the_paper_windows() -> None:
    a, b = OccupancySchedule(seed=0), OccupancySchedule(seed=0)
    days = [date(2017, 6, 1) + timedelta(days=i) for i in range(400)]
    deps = [a.day(d).departure_h for d in days]
    arrs = [a.day(d).arrival_h for d in days]
    assert deps == [b.day(d).departure_h for d in reversed(days)][::-1]  # order of asking does not matter
    assert 7.0 <= min(deps) and max(deps) <= 10.0 and 16.0 <= min(arrs) and max(arrs) <= 20.0
    assert sum(deps) / len(deps) == pytest.approx(8.5, abs=0.15)
    assert sum(arrs) / len(arrs) == pytest.approx(18.0, abs=0.2)
    assert deps != [OccupancySchedule(seed=1).day(d).departure_h for d in days]


def test_occupancy_is_evaluated_at_the_interval_start() -> None:
    sched = OccupancySchedule(seed=3)
    day = sched.day(date(2017, 7, 4))
    start = datetime(2017, 7, 4, tzinfo=DENVER)
    series = sched.occupancy_series(start, 96)
    for k, occ in enumerate(series):
        h = k * 0.25
        assert occ == (1.0 if h < day.departure_h or h >= day.arrival_h else 0.0)
    assert sched.setpoint_c(start) == 24.0 and sched.setpoint_c(start + timedelta(hours=12)) == 32.0


def test_baseline_on_off_band() -> None:
    base = BaselineController(deadband_c=0.5)
    t0 = datetime(2017, 7, 1, tzinfo=DENVER)

    def airflow(temp: float, previous: float) -> float:
        return base.decide(StepContext(t0, temp, 24.0, True, previous)).supply_airflow_m3s

    assert airflow(24.26, 0.0) == 0.16  # on above setpoint + 0.25
    assert airflow(24.25, 0.0) == 0.0  # in the band: stays off
    assert airflow(24.0, 0.16) == 0.16  # in the band: stays on
    assert airflow(23.76, 0.16) == 0.16
    assert airflow(23.74, 0.16) == 0.0  # off below setpoint - 0.25


def test_epw_header_and_bundled_names() -> None:
    names = bundled_weather_names()
    assert {"usa_co_denver", "usa_az_phoenix", "usa_fl_miami", "usa_il_chicago"} <= set(names)
    loc = read_epw(resolve_weather("usa_co_denver")).location
    assert (loc.latitude_deg, loc.longitude_deg, loc.utc_offset_h, loc.elevation_m) == (
        39.72,
        -104.75,
        -7.0,
        1726.0,
    )
    assert read_epw(resolve_weather("usa_il_chicago")).location.utc_offset_h == -6.0
    with pytest.raises(ValueError, match="unknown weather 'atlantis'; valid names: usa_az_phoenix, "):
        resolve_weather("atlantis")


def test_forecast_points_are_interval_values_ending_at_their_timestamps() -> None:
    weather = read_epw(resolve_weather("usa_co_denver"))
    issued = datetime(2017, 7, 1, 13, 0, tzinfo=DENVER)
    points = weather.forecast_points(issued)
    assert len(points) == 96
    assert points[0]["timestamp"] == "2017-07-01T13:15:00-07:00"
    assert points[-1]["timestamp"] == "2017-07-02T13:00:00-07:00"
    # On the hour the dry bulb is the file's value for that hour (row "hour 14" ends at 14:00).
    row_14h = (31 + 28 + 31 + 30 + 31 + 30) * 24 + 13
    assert points[3]["outdoor_temp_c"] == pytest.approx(weather.dry_bulb_c[row_14h])
    assert all(p["solar_w_m2"] >= 0 for p in points)
    night = [p for p in points if p["timestamp"][11:13] in {"00", "01", "02"}]
    assert all(p["solar_w_m2"] == 0 for p in night)


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "simulator_bridge.cli", *args], capture_output=True, text=True, timeout=60
    )


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--weather", "atlantis"], "unknown weather 'atlantis'; valid names: usa_az_phoenix"),
        (["--start", "2017-07-02", "--end", "2017-07-01"], "end 2017-07-01 is before start 2017-07-02"),
        (["--controller", "service"], "the service controller needs --service-url, --building-id, --token"),
        (["--controller", "service", "--service-url", "http://x", "--token", "t"], "needs --building-id"),
        (
            ["--controller", "nope"],
            "unknown controller 'nope'; valid: bacnet, baseline, constant, pi, service, thermostat",
        ),
        (["--start", "June"], "not a date (YYYY-MM-DD): 'June'"),
        (["--house", "colour=3"], "unknown house option(s) ['colour']"),
        (["--airflow", "0.5", "--controller", "constant"], "airflow must be within [0, 0.16]"),
        (["--plot-day", "2018-01-01"], "plot day 2018-01-01 is outside 2017-06-01..2017-08-31"),
    ],
)
def test_bad_arguments_exit_2_with_a_clear_message(args: list[str], message: str, capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        cli.main(["run", "--out", "/nonexistent/never-written", *args])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


def test_out_is_required_and_list_weather() -> None:
    proc = run_cli("run")
    assert proc.returncode == 2 and "--out DIR is required" in proc.stderr
    proc = run_cli("run", "--list-weather")
    assert proc.returncode == 0 and "usa_co_denver" in proc.stdout.split()


def test_the_bridge_never_imports_the_service() -> None:
    """simulator_bridge talks to the service over HTTP only (STYLE.md, layers)."""
    import ast
    from pathlib import Path

    import simulator_bridge

    for path in Path(simulator_bridge.__file__).parent.glob("*.py"):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                names = [node.module or ""]
            assert not any(n == "service" or n.startswith("service.") for n in names), (path.name, names)
