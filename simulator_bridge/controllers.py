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
- "local-constant": the constant-airflow test controller.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime
from typing import Any, Protocol

from .building import MAX_AIRFLOW_M3S

SOURCE_POLICY = "service-policy"
SOURCE_SERVICE_FALLBACK = "service-fallback"
SOURCE_LOCAL_BASELINE = "local-baseline"
SOURCE_CONSTANT = "local-constant"
DECISION_SOURCES = (SOURCE_POLICY, SOURCE_SERVICE_FALLBACK, SOURCE_LOCAL_BASELINE, SOURCE_CONSTANT)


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
        if ctx.zone_temp_c > ctx.setpoint_c + self.half_band_c:
            on = True
        elif ctx.zone_temp_c < ctx.setpoint_c - self.half_band_c:
            on = False
        else:
            on = ctx.previous_airflow_m3s > 0.0
        return Decision(self.on_airflow_m3s if on else 0.0, ctx.setpoint_c, SOURCE_LOCAL_BASELINE, reason)

    def on_reading(self, reading: dict[str, Any]) -> None:
        """Ignore readings (the baseline needs only the zone temperature)."""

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


# name -> factory(config) ; the service controller registers itself in service_client.py.
ControllerFactory = Callable[[Any], Controller]
CONTROLLERS: dict[str, ControllerFactory] = {
    "baseline": lambda cfg: BaselineController(cfg.deadband_c),
    "constant": lambda cfg: ConstantController(cfg.airflow_m3s),
}


def make_controller(name: str, config: Any) -> Controller:
    """Build the controller registered under `name`; ValueError lists the valid names."""
    try:
        factory = CONTROLLERS[name]
    except KeyError:
        raise ValueError(f"unknown controller {name!r}; valid: {', '.join(sorted(CONTROLLERS))}") from None
    return factory(config)
