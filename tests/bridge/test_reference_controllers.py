"""The reference controllers: the on-off thermostat and the PI loop at a constant setpoint.

Pure logic first (the band, the PI on a first-order plant simulated here, anti-windup), then real
EnergyPlus runs of a few days with each.
"""

from __future__ import annotations

import statistics
from datetime import date, datetime, timedelta, timezone

import pytest

from simulator_bridge import cli
from simulator_bridge.controllers import (
    CONTROLLERS,
    DECISION_SOURCES,
    PI_KI_M3S_PER_KH,
    PI_KP_M3S_PER_K,
    SOURCE_PI,
    SOURCE_THERMOSTAT,
    PIController,
    StepContext,
    ThermostatController,
    make_controller,
)
from simulator_bridge.engine import SimulationConfig, run_simulation

DENVER = timezone(timedelta(hours=-7))
T0 = datetime(2017, 7, 1, tzinfo=DENVER)
MAX = 0.16


def ctx(temp_c: float, previous_m3s: float = 0.0, *, occupied: bool = True, k: int = 0) -> StepContext:
    """A step context; the schedule's setpoint (24 / 32) is what the engine passes, never used here."""
    return StepContext(
        T0 + k * timedelta(minutes=15), temp_c, 24.0 if occupied else 32.0, occupied, previous_m3s
    )


# -- thermostat ------------------------------------------------------------------------------------


def test_thermostat_band_holds_its_state_inside() -> None:
    th = ThermostatController(setpoint_c=23.5, deadband_c=0.5)

    def airflow(temp: float, previous: float) -> float:
        return th.decide(ctx(temp, previous)).supply_airflow_m3s

    assert airflow(23.76, 0.0) == MAX  # on above setpoint + 0.25
    assert airflow(23.75, 0.0) == 0.0  # inside the band: stays off
    assert airflow(23.5, 0.0) == 0.0
    assert airflow(23.5, MAX) == MAX  # inside the band: stays on
    assert airflow(23.26, MAX) == MAX
    assert airflow(23.25, 0.05) == MAX  # "on" before is any airflow > 0 (another controller's); on is full
    assert airflow(23.24, MAX) == 0.0  # off below setpoint - 0.25


def test_thermostat_setpoint_is_constant_all_day() -> None:
    th = ThermostatController(setpoint_c=23.0)
    away = th.decide(ctx(24.0, 0.0, occupied=False))  # the schedule would say 32 C: the thermostat ignores it
    home = th.decide(ctx(24.0, 0.0, occupied=True))
    assert away.supply_airflow_m3s == home.supply_airflow_m3s == MAX
    assert away.setpoint_c == home.setpoint_c == 23.0
    assert away.source == SOURCE_THERMOSTAT
    assert ThermostatController(setpoint_c=24.0, deadband_c=0.0).decide(ctx(24.01)).supply_airflow_m3s == MAX


# -- PI ----------------------------------------------------------------------------------------------


class FirstOrderPlant:
    """dT/dt = (T_out - T) / tau + gain_k_per_h - b * u: a zone with a steady load, u in m3/s."""

    def __init__(
        self,
        temp_c: float,
        *,
        outdoor_c: float = 30.0,
        tau_h: float = 20.0,
        gain_k_per_h: float = 0.0,
        cooling_k_per_h_per_m3s: float = 9.375,
    ) -> None:
        self.temp_c, self.outdoor_c, self.tau_h = temp_c, outdoor_c, tau_h
        self.gain_k_per_h, self.b = gain_k_per_h, cooling_k_per_h_per_m3s

    def steady_airflow(self, temp_c: float) -> float:
        return ((self.outdoor_c - temp_c) / self.tau_h + self.gain_k_per_h) / self.b

    def step(self, airflow_m3s: float, dt_h: float = 0.25, substeps: int = 15) -> float:
        h = dt_h / substeps
        for _ in range(substeps):
            self.temp_c += h * (
                (self.outdoor_c - self.temp_c) / self.tau_h + self.gain_k_per_h - self.b * airflow_m3s
            )
        return self.temp_c


def run_loop(pi: PIController, plant: FirstOrderPlant, steps: int) -> tuple[list[float], list[float]]:
    temps, flows = [], []
    for _ in range(steps):
        u = pi.step(plant.temp_c)  # the zone temperature at the interval's start
        temps.append(plant.temp_c)
        flows.append(u)
        plant.step(u)
    return temps, flows


def test_pi_settles_at_its_setpoint_on_a_steady_plant() -> None:
    plant = FirstOrderPlant(27.0)
    temps, flows = run_loop(PIController(setpoint_c=23.75), plant, 4 * 96)
    assert temps[-1] == pytest.approx(23.75, abs=0.01)
    assert max(abs(t - 23.75) for t in temps[-96:]) < 0.01  # settled for the whole last day
    assert flows[-1] == pytest.approx(plant.steady_airflow(23.75), rel=0.02)  # 0.032 m3/s, unsaturated
    # The integral is what removes the offset: proportional action alone stops short of the setpoint.
    p_only, _ = run_loop(PIController(setpoint_c=23.75, ki_m3s_per_kh=0.0), FirstOrderPlant(27.0), 4 * 96)
    assert p_only[-1] - 23.75 > 0.1


def test_pi_defaults_are_the_measured_tuning_and_the_integral_is_clamped() -> None:
    pi = PIController()
    assert (pi.setpoint_c, pi.kp, pi.ki, pi.dt_h) == (24.0, PI_KP_M3S_PER_K, PI_KI_M3S_PER_KH, 0.25)
    assert (PI_KP_M3S_PER_K, PI_KI_M3S_PER_KH) == (0.16, 0.16)
    assert pi.integral_max_kh == pytest.approx(1.0)  # 0.16 m3/s / 0.16 m3/s per K*h
    for _ in range(50):
        assert pi.step(30.0) == MAX
    assert pi.integral_kh == pytest.approx(1.0)
    for _ in range(50):
        assert pi.step(20.0) == 0.0
    assert pi.integral_kh == 0.0
    d = pi.decide(ctx(24.5, occupied=False))
    assert d.source == SOURCE_PI and d.setpoint_c == 24.0
    assert d.supply_airflow_m3s == pytest.approx(0.16 * 0.5 + 0.16 * 0.5 * 0.25)  # kp e + ki e dt


def test_anti_windup_comes_off_saturation_as_soon_as_the_error_changes_sign() -> None:
    clamped, wound = PIController(23.75), PIController(23.75, anti_windup=False)
    for _ in range(48):  # 12 h of a zone 2 K too warm that full airflow cannot pull down
        assert clamped.step(25.75) == wound.step(25.75) == MAX
    # The error changes sign: the zone is now 0.2 K below the setpoint.
    clamped_after = [clamped.step(23.55) for _ in range(20)]
    wound_after = [wound.step(23.55) for _ in range(20)]
    assert min(clamped_after[:2]) < MAX  # off saturation within a step or two
    assert clamped_after[0] == pytest.approx(-0.16 * 0.2 + 0.16 * (1.0 - 0.05))  # kp e + ki (I_max + e dt)
    assert clamped_after[-1] == 0.0  # and the integral unwinds to off within 5 h
    assert wound_after == [MAX] * 20  # still saturated 5 h later: its integral is 24 K*h
    # Below the setpoint the clamp keeps the integral at 0, so a warming zone gets airflow at once.
    cool, unclamped = PIController(23.75), PIController(23.75, anti_windup=False)
    for _ in range(48):
        cool.step(22.75)
        unclamped.step(22.75)
    assert cool.step(24.25) > 0.0
    assert unclamped.step(24.25) == 0.0


def test_anti_windup_limits_the_overcooling_after_a_heat_wave() -> None:
    """A day whose load full airflow cannot meet (the zone sits at 25.3 C), then a mild one."""
    lowest, saturated = {}, {}
    for anti_windup in (True, False):
        plant = FirstOrderPlant(26.0, gain_k_per_h=1.25)  # needs 0.18 m3/s at 23.75 C: saturated all day
        pi = PIController(23.75, anti_windup=anti_windup)
        hot, _ = run_loop(pi, plant, 96)
        assert hot[-1] == pytest.approx(25.3, abs=0.05)
        plant.gain_k_per_h = 0.3  # needs 0.05 m3/s
        temps, flows = run_loop(pi, plant, 96)
        lowest[anti_windup] = min(temps)
        saturated[anti_windup] = sum(1 for f in flows if f >= MAX)
    assert lowest[True] > 23.75 - 0.5 and saturated[True] <= 8  # comes off full airflow within 2 h
    assert lowest[False] < 23.75 - 5.0 and saturated[False] > 40  # overcools to ~17 C for half a day


def test_pi_rejects_negative_gains() -> None:
    with pytest.raises(ValueError, match="gains"):
        PIController(kp_m3s_per_k=-0.1)


# -- registry and CLI --------------------------------------------------------------------------------


def test_registry_builds_both_from_the_run_config() -> None:
    assert {SOURCE_THERMOSTAT, SOURCE_PI} <= set(DECISION_SOURCES)
    assert {"thermostat", "pi"} <= set(CONTROLLERS)
    th = make_controller("thermostat", SimulationConfig(setpoint_c=23.0, deadband_c=0.4))
    assert isinstance(th, ThermostatController) and (th.setpoint_c, th.half_band_c) == (23.0, 0.2)
    pi = make_controller("pi", SimulationConfig(setpoint_c=23.9, kp_m3s_per_k=0.1, ki_m3s_per_kh=0.2))
    assert isinstance(pi, PIController) and (pi.setpoint_c, pi.kp, pi.ki) == (23.9, 0.1, 0.2)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--controller", "pi", "--kp", "-1"], "PI gains --kp and --ki must be >= 0"),
        (["--controller", "thermostat", "--setpoint", "80"], "setpoint must be within [10, 35] C"),
        (["--controller", "thermostat", "--deadband", "-0.5"], "deadband must be >= 0"),
    ],
)
def test_bad_reference_options_exit_2(args: list[str], message: str, capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        cli.main(["run", "--out", "/nonexistent/never-written", *args])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


# -- real EnergyPlus ---------------------------------------------------------------------------------

MILD_START, MILD_END = date(2017, 8, 20), date(2017, 8, 24)  # five days the air system can hold at 23.75


def occupied_afternoon_temps(result) -> list[float]:
    return [
        s.zone_temp_start_c
        for s in result.steps
        if s.occupied and datetime.fromisoformat(s.interval_start).hour >= 12
    ]


@pytest.mark.parametrize("setpoint", [23.75, 24.5])
def test_pi_holds_the_zone_near_its_setpoint_in_energyplus(setpoint: float) -> None:
    result = run_simulation(
        SimulationConfig(controller="pi", setpoint_c=setpoint, start=MILD_START, end=MILD_END)
    )
    assert result.controller_counts == {SOURCE_PI: 5 * 96}
    temps = occupied_afternoon_temps(result)
    assert len(temps) > 50
    assert statistics.fmean(temps) == pytest.approx(setpoint, abs=0.15)
    airflows = [s.supply_airflow_command_m3s for s in result.steps]
    assert all(0.0 <= a <= MAX for a in airflows)
    # A PI modulates: most intervals are between off and full airflow, not on-off.
    assert sum(1 for a in airflows if 0.0 < a < MAX) > len(airflows) / 2
    assert {s.setpoint_c for s in result.steps} == {setpoint}


def test_thermostat_in_energyplus_is_on_off_at_its_constant_setpoint() -> None:
    result = run_simulation(
        SimulationConfig(controller="thermostat", setpoint_c=23.5, start=MILD_START, end=MILD_END)
    )
    assert result.controller_counts == {SOURCE_THERMOSTAT: 5 * 96}
    assert {s.supply_airflow_command_m3s for s in result.steps} == {0.0, MAX}
    for s in result.steps:  # the rule at the zone temperature the interval started with, occupied or not
        if s.zone_temp_start_c > 23.75:
            assert s.supply_airflow_command_m3s == MAX
        elif s.zone_temp_start_c < 23.25:
            assert s.supply_airflow_command_m3s == 0.0
    away = [s.zone_temp_start_c for s in result.steps if not s.occupied]
    assert max(away) < 25.0  # no 32 C setback while the house is empty
    assert statistics.fmean(occupied_afternoon_temps(result)) == pytest.approx(23.5, abs=0.25)
