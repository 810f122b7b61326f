"""EnergyPlus virtual testbed: a simulated house driven by a local or a remote (HTTP) controller.

Public surface:
    run_simulation(SimulationConfig) -> SimulationResult   (simulator_bridge.engine; the two types:
                                                             simulator_bridge.simulation)
    compute_kpis(rows, ...) -> dict                         (simulator_bridge.kpis, no EnergyPlus import)
    HouseConfig, build_epjson                               (simulator_bridge.building)
    OccupancySchedule                                       (simulator_bridge.occupancy)
The bridge talks to the service over HTTP only; it never imports `service`.
"""

from .building import HouseConfig, build_epjson
from .engine import run_simulation
from .kpis import compute_kpis
from .occupancy import OccupancySchedule
from .simulation import SimulationConfig, SimulationResult

__all__ = [
    "HouseConfig",
    "OccupancySchedule",
    "SimulationConfig",
    "SimulationResult",
    "build_epjson",
    "compute_kpis",
    "run_simulation",
]
