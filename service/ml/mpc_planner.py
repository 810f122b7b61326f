"""The exact MPC (service.control.mpc) on a champion's frozen ModNN, for decisions and evaluation.

ModNN is affine in the HVAC power with a Jacobian that depends on the weights only
(service.ml.models), so one Jacobian computed at load serves every decision: a decision
predicts the free response (HVAC off) with the fast model and solves the horizon's LP. The
load checks the premise on a second random window and refuses a model that is not affine
(the LSTM), so the caller serves the control law instead.
"""

from __future__ import annotations

import numpy as np

from service.control import mpc
from service.ml import metrics as M
from service.ml.data import ReadingsFrame, Windows
from service.ml.serving import ServingPlanner, _random_windows

AFFINE_RTOL = 1e-6  # largest Jacobian difference between two windows, relative to its largest entry


class NotAffineError(ValueError):
    """The model's response to the HVAC power is not affine with a constant Jacobian: no exact MPC."""


def _windows(arrays: dict[str, np.ndarray], f: int) -> Windows:
    b = arrays["hist_temp"].shape[0]
    return Windows(**{"fut_u": np.zeros((b, f)), **arrays}, target=np.full((b, f), np.nan),
                   decision_index=np.zeros(b, dtype=np.int64))


class MpcPlanner:
    """MPC plans of one champion: the gain dT/du (K, K) degC per W once, the LP per decision."""

    def __init__(self, planner: ServingPlanner) -> None:
        self.planner = planner
        tm = planner.policy.model
        self.model = tm
        h, f = planner.history_steps, planner.horizon_steps
        w = _windows(_random_windows(np.random.default_rng(1), 2, h, f), f)
        gains = [M.jacobian_dT_du(tm.model, w, tm.scalers, index=i) / 1000.0 for i in range(2)]  # degC per W
        scale = float(np.max(np.abs(gains[0])))
        if not scale > 0 or float(np.max(np.abs(gains[0] - gains[1]))) > AFFINE_RTOL * scale:
            raise NotAffineError(f"the {tm.kind} model's response to the HVAC power is not affine")
        if np.any(gains[0] < -AFFINE_RTOL * scale):
            raise NotAffineError(f"the {tm.kind} model's gain dT/du has negative entries")
        self.gain_c_per_w = np.maximum(gains[0], 0.0)
        self.recurrence = mpc.recurrence(self.gain_c_per_w)
        self.horizon_steps = f

    def free_response(self, history: ReadingsFrame, *, outdoor_temp_c, solar_w_m2, occupancy) -> np.ndarray:
        """(K,) predicted zone temperature (degC) with the HVAC off after the last row of ``history``."""
        w = self.model.future_windows(history, outdoor_temp_c=outdoor_temp_c, solar_w_m2=solar_w_m2,
                                      occupancy=occupancy)
        return self.planner.predict_windows(w)[0]

    def problem(self, history: ReadingsFrame, *, outdoor_temp_c, solar_w_m2, occupancy, occupied_upper_c,
                unoccupied_upper_c, lower_c, price, peak, supply_temp_c: float, airflow_max_m3s: float,
                air_heat_capacity_j_m3k: float, free_temp_c: np.ndarray | None = None) -> mpc.MpcProblem:
        """The decision's LP: forecasts and bounds (K,) and the actuator (W, m3/s, J/(m3 K))."""
        k = self.horizon_steps
        free = free_temp_c if free_temp_c is not None else self.free_response(
            history, outdoor_temp_c=outdoor_temp_c, solar_w_m2=solar_w_m2, occupancy=occupancy)
        kv = air_heat_capacity_j_m3k * airflow_max_m3s
        upper = np.broadcast_to(np.asarray(unoccupied_upper_c, dtype=float), (k,))
        return mpc.MpcProblem(
            free_temp_c=np.asarray(free, dtype=float), gain_c_per_w=self.gain_c_per_w,
            zone_temp_c=float(history.zone_temp_c[-1]),
            occupied_upper_c=np.broadcast_to(np.asarray(occupied_upper_c, dtype=float), (k,)),
            unoccupied_upper_c=upper, occupancy_prob=np.asarray(occupancy, dtype=float),
            price=np.asarray(price, dtype=float), peak=np.asarray(peak, dtype=bool),
            max_cooling_w=kv * max(float(upper.max()) - supply_temp_c, 0.0), delivery_w_per_k=kv,
            supply_temp_c=supply_temp_c,
            lower_c=None if lower_c is None else np.broadcast_to(np.asarray(lower_c, dtype=float), (k,)),
            gain_recurrence=self.recurrence,
        )

    def plan(self, history: ReadingsFrame, *, weights: mpc.MpcWeights, **problem_kw) -> mpc.MpcPlan:
        """Solve the decision's LP (:meth:`problem`'s arguments) with the operator's ``weights``."""
        return mpc.solve(self.problem(history, **problem_kw), weights)
