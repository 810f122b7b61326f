"""The demo's controller comparison without a service: dominance, the report's control table, the figure,
and the runner of the local EnergyPlus runs."""

from __future__ import annotations

import argparse
import json
import sys
import time
from datetime import date, datetime, timedelta, timezone
from pathlib import Path

import pytest

from service import demo
from simulator_bridge.kpis import compute_kpis
from simulator_bridge.pareto import (
    ControlPoint,
    better_on_both,
    compare_with_references,
    dominates,
    pareto_front,
)

# -- the pure comparison -----------------------------------------------------------------------------


def P(name: str, v: float, e: float, peak: float | None = None) -> ControlPoint:
    return ControlPoint(name, v, e, peak)


def test_dominance_and_better_on_both() -> None:
    a, b = P("a", 1.0, 2000.0), P("b", 1.2, 2100.0)
    assert dominates(a, b) and better_on_both(a, b)
    assert not dominates(b, a) and not better_on_both(b, a)
    tie = P("tie", 1.0, 2100.0)  # equal violation, less energy than b: dominates b, but not better on both
    assert dominates(a, tie) and not better_on_both(a, tie)
    assert not dominates(a, a) and not better_on_both(a, a)  # a point never dominates itself
    trade = P("trade", 0.6, 2300.0)  # better on violation, worse on energy: neither way
    assert not dominates(trade, a) and not dominates(a, trade)


def test_pareto_front_keeps_only_undominated_points_by_violation() -> None:
    pts = [P("pi_23.5", 0.85, 2172), P("pi_23.75", 1.01, 2086), P("pi_23.9", 1.24, 2032),
           P("th_23", 0.63, 2301), P("th_23.5", 0.98, 2106), P("th_24", 2.82, 1895), P("worse", 1.3, 2200)]
    assert [p.name for p in pareto_front(pts)] == ["th_23", "pi_23.5", "th_23.5", "pi_23.75", "pi_23.9", "th_24"]
    assert "worse" not in {p.name for p in pareto_front(pts)}


def test_compare_with_references_names_the_nearest_front_reference_and_who_beats_the_candidate() -> None:
    refs = [P("pi_23.75", 1.01, 2086, 1743), P("pi_23.9", 1.24, 2032, 1744), P("th_23", 0.63, 2301, 1740),
            P("dominated", 1.5, 2300, 1800)]
    # Between the PI loops: better energy than 23.75, better violation than 23.9; nothing beats it on both.
    cand = P("modnn", 1.10, 2050, 1300)
    res = compare_with_references(cand, refs)
    assert res["references_better_on_both"] == [] and res["references_dominating"] == []
    assert res["candidate_on_front"] is True
    assert res["best_reference"] in ("pi_23.75", "pi_23.9")
    assert "dominated" not in res["reference_front"]
    by = {e["name"]: e for e in res["per_reference"]}
    assert (by["pi_23.75"]["violation"], by["pi_23.75"]["energy"], by["pi_23.75"]["peak"]) == (
        "worse", "better", "better")
    assert by["dominated"]["candidate_better_on_both"] is True
    # The control law's result once: 1.41 degC*h/day, 2328 kWh: both PI loops and the thermostat at 23 beat it.
    today = compare_with_references(P("modnn", 1.41, 2328, 1488), refs)
    assert today["references_better_on_both"] == ["pi_23.75", "pi_23.9", "th_23"]
    assert today["candidate_on_front"] is False
    # Nearest with each axis scaled by the spread of all the points (0.87 degC*h/day, 296 kWh): the thermostat
    # at 23 (0.78 and 27 away: 0.90) before the PI at 23.75 (0.40 and 242 away: 0.94).
    assert today["best_reference"] == "th_23"
    assert compare_with_references(cand, [])["best_reference"] is None


def test_an_equal_value_is_not_better() -> None:
    res = compare_with_references(P("modnn", 1.0, 2000), [P("same", 1.0, 2000)])
    assert res["per_reference"][0]["violation"] == "equal" and res["references_better_on_both"] == []
    assert res["candidate_on_front"] is True


# -- the demo's reference runs and report --------------------------------------------------------------


def test_reference_runs_are_the_issues_six_constant_setpoint_controllers() -> None:
    refs = demo.reference_runs()
    assert [(r.controller, r.args) for r in refs] == [
        ("pi", ("--setpoint", "23.5")), ("pi", ("--setpoint", "23.75")), ("pi", ("--setpoint", "23.9")),
        ("thermostat", ("--setpoint", "23")), ("thermostat", ("--setpoint", "23.5")),
        ("thermostat", ("--setpoint", "24")),
    ]
    names = [r.name for r in demo.local_runs()]
    assert names[:2] == ["baseline", "full_airflow"] and len(set(names)) == len(names) == 8
    # every local run is a valid modnn-bridge command line
    from simulator_bridge import cli

    for r in demo.local_runs():
        cli.build_parser().parse_args(["run", "--controller", r.controller, *r.args, "--out", "x"])


DENVER = timezone(timedelta(hours=-7))


def rows(temp_c: float, cooling_w: float, days: int = 2) -> list[dict[str, object]]:
    """Readings of `days` occupied days at a constant zone temperature and cooling power."""
    t0 = datetime(2017, 7, 1, tzinfo=DENVER)
    return [
        {"timestamp": (t0 + (k + 1) * timedelta(minutes=15)).isoformat(), "zone_temp_c": temp_c,
         "occupancy": 1.0, "hvac_power_w": -cooling_w}
        for k in range(days * 96)
    ]


# (zone temp, cooling W) per run: violation per day = (T - 24) * 24 h, energy = W * 48 h
FAKE_RUNS = {
    "baseline": (24.3, 1000.0),
    "full_airflow": (24.0, 2500.0),
    "pi_23.5": (24.03, 1900.0),
    "pi_23.75": (24.04, 1850.0),
    "pi_23.9": (24.05, 1800.0),
    "thermostat_23": (24.02, 2000.0),
    "thermostat_23.5": (24.04, 1900.0),
    "thermostat_24": (24.1, 1700.0),
}


def fake_report(modnn: tuple[float, float]) -> tuple[argparse.Namespace, dict, dict]:
    comparison = {name: compute_kpis(rows(*tw)) for name, tw in FAKE_RUNS.items()}
    comparison["modnn"] = compute_kpis(rows(*modnn))
    comparison["baseline_whole_period"] = comparison["baseline"]
    comparison["modnn_whole_period"] = comparison["modnn"]
    state = {"models": [], "runs": [], "sources": {"policy": 192}, "first_policy_day": date(2017, 6, 30),
             "first_policy_timestamp": "2017-06-30T07:00:00Z", "figures": {}}
    args = argparse.Namespace(weather="usa_co_denver", start="2017-06-01", end="2017-07-02", seed=0,
                              first_training_days=14, retrain_every_days=7, kinds="modnn")
    return args, demo._kpis_json(args, state, comparison, 60.0), state


def test_report_shows_every_controller_in_one_table_with_the_verdict() -> None:
    args, report, state = fake_report((24.035, 1750.0))  # 0.84 degC*h/day, 84 kWh: beats every PI
    json.dumps(report)  # kpis.json is JSON
    assert set(report["references"]) == {r.name for r in demo.reference_runs()}
    assert report["references"]["pi_23.9"]["occupied_violation_ch_per_day_mean"] == pytest.approx(1.2)
    assert report["references"]["pi_23.9"]["cooling_energy_kwh"] == pytest.approx(86.4)
    assert report["control_comparison"]["references_better_on_both"] == []
    md = demo._report_md(args, report, state)
    assert md.startswith("# Closed-loop virtual testbed")
    table = [ln for ln in md.splitlines() if ln.startswith("| ") and "kWh" not in ln and "---" not in ln]
    labels = [ln.split(" | ")[0][2:] for ln in table if "degC*h" not in ln]
    for label in ("**ModNN service**", "PI 23.75 C all day", "on-off 23 C all day", "on-off 24 C all day",
                  "setback on-off 24 C occupied / 32 C away (the paper's baseline)",
                  "full airflow every interval (the air system's comfort bound)"):
        assert label in labels, label
    assert "| PI 23.9 C all day | 1.20 | 86 | 1800 | 1800 | better / better / better |" in md
    assert "Best reference controller: **" in md
    assert "No reference controller is better than the ModNN service on both" in md
    assert "The product's targets" in md and "## Training runs" in md and "## Models" in md


def test_report_names_the_references_that_beat_the_service_on_both() -> None:
    args, report, state = fake_report((24.06, 1950.0))  # 1.44 degC*h/day, 93.6 kWh
    assert report["control_comparison"]["references_better_on_both"] == [
        "pi_23.5", "pi_23.75", "pi_23.9", "thermostat_23.5"]
    assert report["control_comparison"]["best_reference"] in report["control_comparison"]["reference_front"]
    md = demo._report_md(args, report, state)
    assert ("Better than the ModNN service on both occupied violation and cooling energy: **PI 23.5 C all day, "
            "PI 23.75 C all day, PI 23.9 C all day, on-off 23.5 C all day**.") in md
    t = report["targets"]
    assert t["cooling_energy_kwh"]["max"] == pytest.approx(86.4) and t["cooling_energy_kwh"]["reached"] is False
    assert t["mean_daily_peak_15_18_w"]["max"] == pytest.approx(0.7 * 1800.0)


def test_pareto_figure_is_a_png(tmp_path: Path) -> None:
    _, report, _ = fake_report((24.035, 1750.0))
    name = demo._pareto_figure(report, tmp_path)
    assert name == "control_pareto.png"
    assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# -- the local runner ----------------------------------------------------------------------------------


def test_local_runner_runs_everything_at_most_two_at_a_time(tmp_path: Path) -> None:
    script = ("import sys, time; open(sys.argv[1], 'a').write(f'{time.time()} start\\n'); time.sleep(0.4); "
              "open(sys.argv[1], 'a').write(f'{time.time()} end\\n'); sys.exit(int(sys.argv[2]))")
    commands = {
        f"r{i}": ([sys.executable, "-c", script, str(tmp_path / f"r{i}.txt"), "1" if i == 4 else "0"],
                  tmp_path / f"r{i}.log")
        for i in range(5)
    }
    started = time.monotonic()
    runner = demo.LocalRunner(commands, parallel=2).start()
    assert time.monotonic() - started < 0.3  # start() does not wait
    codes = runner.wait()
    runner.stop()
    assert codes == {"r0": 0, "r1": 0, "r2": 0, "r3": 0, "r4": 1}
    events = []
    for i in range(5):
        for line in (tmp_path / f"r{i}.txt").read_text().splitlines():
            t, what = line.split()
            events.append((float(t), 1 if what == "start" else -1))
    running = peak = 0
    for _, delta in sorted(events):
        running += delta
        peak = max(peak, running)
    assert peak == 2  # two at a time, never three
    assert all((tmp_path / f"r{i}.log").exists() for i in range(5))


def test_local_runner_stop_terminates_running_and_starts_nothing_more(tmp_path: Path) -> None:
    sleeper = [sys.executable, "-c", "import time; time.sleep(60)"]
    runner = demo.LocalRunner({f"s{i}": (sleeper, tmp_path / f"s{i}.log") for i in range(4)}, parallel=2).start()
    time.sleep(0.5)
    t0 = time.monotonic()
    runner.stop()
    assert time.monotonic() - t0 < 10
    assert len(runner.procs) == 2 and all(p.poll() is not None for p in runner.procs.values())
    assert runner.wait()["s3"] == -1  # never started
