"""Controllers the bridge can run at the control point of every 15-minute interval.

A controller sees a `StepContext` at the start of the interval it controls and
returns a `Decision` (supply airflow for that interval and who decided). After
the interval it receives the finished reading (`on_reading`), which the service
controller forwards to the service.

Decision sources recorded per step (and counted in kpis.json):
- "service-policy": the service answered with its control-law policy,
- "service-fallback": the service answered with its own safe fallback,
- "local-baseline": the bridge's on-off baseline decided (the baseline
  controller, or the service controller when the service failed this step),
- "local-constant": the constant-airflow test controller,
- "local-thermostat": the on-off thermostat at a constant setpoint (reference),
- "local-pi": the PI loop at a constant setpoint (reference),
- "bacnet-command": a BACnet client (the gateway) commands the house as a BACnet device
  (`--controller bacnet`; when nobody does, the relinquish default is "local-baseline").

The two reference controllers are what a building owner would install instead of
a model-based controller; `modnn demo` scores the service against them on the same
house, weather, seed and days.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime
from typing import Any, Protocol

from .building import MAX_AIRFLOW_M3S

PREDICTION_LEADS = (1, 4, 16)  # steps ahead of a plan's predicted temperature kept in decisions.csv
SOURCE_POLICY = "service-policy"
SOURCE_SERVICE_FALLBACK = "service-fallback"
SOURCE_LOCAL_BASELINE = "local-baseline"
SOURCE_CONSTANT = "local-constant"
SOURCE_THERMOSTAT = "local-thermostat"
SOURCE_PI = "local-pi"
SOURCE_BACNET = "bacnet-command"
DECISION_SOURCES = (
    SOURCE_POLICY,
    SOURCE_SERVICE_FALLBACK,
    SOURCE_LOCAL_BASELINE,
    SOURCE_CONSTANT,
    SOURCE_THERMOSTAT,
    SOURCE_PI,
    SOURCE_BACNET,
)

STEP_HOURS = 0.25  # one control interval
# PI gains tuned on the testbed house (CONTROL.md): airflow per K of error and per K*h of integral.
PI_KP_M3S_PER_K = 0.16
PI_KI_M3S_PER_KH = 0.16


@dataclass(frozen=True)
class StepContext:
    """What a controller knows at the start of the interval [interval_start, interval_start + 15 min)."""

    interval_start: datetime  # local standard time, fixed UTC offset
    zone_temp_c: float  # zone air temperature at interval_start (end of the previous interval)
    setpoint_c: float  # active cooling setpoint of this interval (24 occupied / 32 unoccupied)
    occupied: bool  # occupancy of this interval (already actuated)
    previous_airflow_m3s: float  # airflow applied during the previous interval


@dataclass(frozen=True)
class Decision:
    """Supply airflow for one interval and the record of who decided it."""

    supply_airflow_m3s: float  # in [0, MAX_AIRFLOW_M3S]
    setpoint_c: float
    source: str  # one of DECISION_SOURCES
    reason: str = ""
    latency_ms: float | None = None  # service round trips of this step, if any
    # The plan's predicted zone temperature PREDICTION_LEADS steps ahead (degC; None where the plan has
    # none) and its planned power of this interval (W): what the closed loop's prediction error is
    # computed from.
    predicted_zone_temp_c: tuple[float | None, ...] = ()
    planned_power_w: float | None = None


class Controller(Protocol):
    """The interface the engine drives."""

    def decide(self, ctx: StepContext) -> Decision:
        """Return the decision for the interval starting at ctx.interval_start."""
        ...

    def on_reading(self, reading: dict[str, Any]) -> None:
        """Receive the reading of the interval that just ended (CSV columns, ISO timestamp)."""
        ...

    def close(self) -> None:
        """Flush and release resources at the end of the run."""
        ...


def clip_airflow(airflow_m3s: float) -> float:
    """Clip an airflow command to the supply fan's range [0, 0.16] m3/s."""
    return min(MAX_AIRFLOW_M3S, max(0.0, float(airflow_m3s)))


def on_off(temp_c: float, setpoint_c: float, half_band_c: float, was_on: bool) -> bool:
    """On-off rule with a centred band: on above setpoint + half band, off below setpoint - half band,
    otherwise keep the previous state."""
    if temp_c > setpoint_c + half_band_c:
        return True
    if temp_c < setpoint_c - half_band_c:
        return False
    return was_on


class BaselineController:
    """On-off control with a deadband (paper Table 1: 0.5 C).

    Full flow when the zone is above setpoint + band/2, off below setpoint - band/2,
    otherwise keep the previous state. The state is taken from the airflow that was
    actually applied in the previous interval, so the baseline takes over smoothly
    from any other controller (service outage steps).
    """

    def __init__(self, deadband_c: float = 0.5, on_airflow_m3s: float = MAX_AIRFLOW_M3S) -> None:
        self.half_band_c = deadband_c / 2.0
        self.on_airflow_m3s = on_airflow_m3s

    def decide(self, ctx: StepContext, reason: str = "on-off baseline") -> Decision:
        """Return the on-off decision for ctx's interval."""
        on = on_off(ctx.zone_temp_c, ctx.setpoint_c, self.half_band_c, ctx.previous_airflow_m3s > 0.0)
        return Decision(self.on_airflow_m3s if on else 0.0, ctx.setpoint_c, SOURCE_LOCAL_BASELINE, reason)

    def on_reading(self, reading: dict[str, Any]) -> None:
        """Ignore readings (the baseline needs only the zone temperature)."""

    def close(self) -> None:
        """Nothing to release."""


class ThermostatController:
    """Reference: on-off at one constant setpoint all day, occupied or not.

    The same centred band as the baseline (hold the state inside it) and full airflow
    when on; only the setpoint differs: it ignores the 24 / 32 C occupancy schedule.
    """

    def __init__(
        self,
        setpoint_c: float = 24.0,
        deadband_c: float = 0.5,
        on_airflow_m3s: float = MAX_AIRFLOW_M3S,
    ) -> None:
        if deadband_c < 0:
            raise ValueError("the deadband must be >= 0")
        self.setpoint_c = float(setpoint_c)
        self.half_band_c = deadband_c / 2.0
        self.on_airflow_m3s = clip_airflow(on_airflow_m3s)

    def decide(self, ctx: StepContext) -> Decision:
        """Return the on-off decision at the constant setpoint."""
        on = on_off(ctx.zone_temp_c, self.setpoint_c, self.half_band_c, ctx.previous_airflow_m3s > 0.0)
        return Decision(
            self.on_airflow_m3s if on else 0.0,
            self.setpoint_c,
            SOURCE_THERMOSTAT,
            f"thermostat {self.setpoint_c:g} C {'on' if on else 'off'}",
        )

    def on_reading(self, reading: dict[str, Any]) -> None:
        """Ignore readings (the thermostat needs only the zone temperature)."""

    def close(self) -> None:
        """Nothing to release."""


class PIController:
    """Reference: PI loop on the zone temperature -> supply airflow, one constant setpoint all day.

    Evaluated once per 15-minute interval on the zone temperature at the interval's start:

        e_k = T_k - setpoint                                  (K; > 0 when too warm)
        I_k = clamp(I_{k-1} + e_k * dt, 0, airflow_max / ki)   (K*h, dt = 0.25 h)
        u_k = clip(kp * e_k + ki * I_k, 0, airflow_max)        (m3/s)

    Anti-windup is the clamp on the integral: the integral term alone can never ask for
    more than full airflow (nor for less than none), so after a long saturation the
    airflow comes off its bound as soon as the error changes sign, instead of waiting
    for an integral wound far past the bound to unwind. `anti_windup=False` drops the
    clamp (only to show what it prevents).
    """

    def __init__(
        self,
        setpoint_c: float = 24.0,
        kp_m3s_per_k: float = PI_KP_M3S_PER_K,
        ki_m3s_per_kh: float = PI_KI_M3S_PER_KH,
        *,
        airflow_max_m3s: float = MAX_AIRFLOW_M3S,
        dt_h: float = STEP_HOURS,
        anti_windup: bool = True,
    ) -> None:
        if kp_m3s_per_k < 0 or ki_m3s_per_kh < 0:
            raise ValueError("PI gains must be >= 0")
        self.setpoint_c = float(setpoint_c)
        self.kp = float(kp_m3s_per_k)
        self.ki = float(ki_m3s_per_kh)
        self.airflow_max_m3s = clip_airflow(airflow_max_m3s)
        self.dt_h = float(dt_h)
        self.anti_windup = anti_windup
        self.integral_max_kh = self.airflow_max_m3s / self.ki if self.ki > 0 else 0.0
        self.integral_kh = 0.0  # K*h

    def step(self, zone_temp_c: float) -> float:
        """Advance the loop by one interval and return its airflow, m3/s."""
        error_k = zone_temp_c - self.setpoint_c
        integral = self.integral_kh + error_k * self.dt_h
        if self.anti_windup:
            integral = min(self.integral_max_kh, max(0.0, integral))
        self.integral_kh = integral
        return min(self.airflow_max_m3s, max(0.0, self.kp * error_k + self.ki * integral))

    def decide(self, ctx: StepContext) -> Decision:
        """Return the PI airflow for ctx's interval (one call per interval: it integrates)."""
        airflow = self.step(ctx.zone_temp_c)
        return Decision(
            airflow,
            self.setpoint_c,
            SOURCE_PI,
            f"pi {self.setpoint_c:g} C, integral {self.integral_kh:.3f} K*h",
        )

    def on_reading(self, reading: dict[str, Any]) -> None:
        """Ignore readings (the loop uses the zone temperature at the interval's start)."""

    def close(self) -> None:
        """Nothing to release."""


class ConstantController:
    """A fixed airflow every step (test fixture: more airflow must give a cooler zone)."""

    def __init__(self, airflow_m3s: float) -> None:
        self.airflow_m3s = clip_airflow(airflow_m3s)

    def decide(self, ctx: StepContext) -> Decision:
        """Return the constant airflow."""
        return Decision(self.airflow_m3s, ctx.setpoint_c, SOURCE_CONSTANT, "constant airflow")

    def on_reading(self, reading: dict[str, Any]) -> None:
        """Ignore readings."""

    def close(self) -> None:
        """Nothing to release."""


# name -> factory(config) ; the service and bacnet controllers register themselves in service_client.py
# and bacnet_device.py.
ControllerFactory = Callable[[Any], Controller]
CONTROLLERS: dict[str, ControllerFactory] = {
    "baseline": lambda cfg: BaselineController(cfg.deadband_c),
    "constant": lambda cfg: ConstantController(cfg.airflow_m3s),
    "thermostat": lambda cfg: ThermostatController(cfg.setpoint_c, cfg.deadband_c),
    "pi": lambda cfg: PIController(cfg.setpoint_c, cfg.kp_m3s_per_k, cfg.ki_m3s_per_kh),
}


def make_controller(name: str, config: Any) -> Controller:
    """Build the controller registered under `name`; ValueError lists the valid names."""
    try:
        factory = CONTROLLERS[name]
    except KeyError:
        raise ValueError(f"unknown controller {name!r}; valid: {', '.join(sorted(CONTROLLERS))}") from None
    return factory(config)
