"""Fixtures for the bridge tests: real EnergyPlus week runs, shared per session (each < 1 s of EnergyPlus)."""

from __future__ import annotations

from datetime import date
from pathlib import Path

import pytest

from simulator_bridge.engine import SimulationConfig, SimulationResult, run_simulation

WEEK_START = date(2017, 7, 1)
WEEK_END = date(2017, 7, 7)


def week_config(**overrides: object) -> SimulationConfig:
    """A one-week Denver run in July (672 steps)."""
    values: dict[str, object] = {"start": WEEK_START, "end": WEEK_END, "out_dir": None}
    values.update(overrides)
    return SimulationConfig(**values)  # type: ignore[arg-type]


@pytest.fixture(scope="session")
def baseline_week(tmp_path_factory: pytest.TempPathFactory) -> SimulationResult:
    """The baseline controller for July 1-7, with output files."""
    out: Path = tmp_path_factory.mktemp("baseline_week")
    return run_simulation(week_config(out_dir=out, plot_day=date(2017, 7, 3)))


@pytest.fixture(scope="session")
def constant_weeks() -> dict[float, SimulationResult]:
    """Constant-airflow runs for July 1-7 (no output files)."""
    return {
        q: run_simulation(week_config(controller="constant", airflow_m3s=q)) for q in (0.0, 0.04, 0.08, 0.16)
    }
