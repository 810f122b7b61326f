"""The exact MPC (service.control.mpc) on a champion's frozen ModNN, for decisions and evaluation.

ModNN is affine in the HVAC power with a Jacobian that depends on the weights only
(service.ml.models), so one Jacobian computed at load serves every decision: a decision
predicts the free response (HVAC off) with the fast model and solves the horizon's LP. The
load checks the premise on a second random window and refuses a model that is not affine
(the LSTM), so the caller serves the control law instead.
"""

from __future__ import annotations

import threading
from dataclasses import asdict
from typing import Any

import numpy as np

from service.control import mpc
from service.ml.data import ReadingsFrame, Windows, time_split, window_starts
from service.ml.policy import TrainedPolicy, forecast_inputs, typical_occupancy
from service.ml.serving import ServingPlanner, _random_windows

AFFINE_RTOL = 1e-6  # largest Jacobian difference between two windows, relative to its largest entry


class NotAffineError(ValueError):
    """The model's response to the HVAC power is not affine with a constant Jacobian: no exact MPC."""


def _windows(arrays: dict[str, np.ndarray], f: int) -> Windows:
    b = arrays["hist_temp"].shape[0]
    return Windows(**{"fut_u": np.zeros((b, f)), **arrays}, target=np.full((b, f), np.nan),
                   decision_index=np.zeros(b, dtype=np.int64))


def impulse_gain(tm: Any, w: Windows, predict: Any = None) -> np.ndarray:
    """dT_k / du_j (K, K), degC per W, of one window, from one batched prediction: HVAC off and a 1 kW
    cooling impulse at each step (exact for a model affine in u; autograd's Jacobian takes K backward
    passes, seconds on a loaded machine, while the champion loads). ``predict``: windows -> (B, K) degC,
    by default ``tm.predict_windows``."""
    f = w.fut_u.shape[1]
    batch = w.take(np.zeros(f + 1, dtype=np.int64))
    u = np.zeros((f + 1, f))
    u[1:] = np.diag(np.full(f, tm.scalers.u(-1000.0)))
    temp = (predict or tm.predict_windows)(batch.with_u(u))  # (K + 1, K) degC
    return (temp[0][:, None] - temp[1:].T) / 1000.0  # column j: the response to the impulse at j


class MpcPlanner:
    """MPC plans of one champion: the gain dT/du (K, K) degC per W once, the LP per decision."""

    def __init__(self, planner: ServingPlanner) -> None:
        self.planner = planner
        tm = planner.policy.model
        self.model = tm
        h, f = planner.history_steps, planner.horizon_steps
        w = _windows(_random_windows(np.random.default_rng(1), 2, h, f), f)
        # degC per W, through the fast model that serves the decisions
        gains = [impulse_gain(tm, w.take(slice(i, i + 1)), planner.predict_windows) for i in range(2)]
        scale = float(np.max(np.abs(gains[0])))
        if not scale > 0 or float(np.max(np.abs(gains[0] - gains[1]))) > AFFINE_RTOL * scale:
            raise NotAffineError(f"the {tm.kind} model's response to the HVAC power is not affine")
        if np.any(gains[0] < -AFFINE_RTOL * scale):
            raise NotAffineError(f"the {tm.kind} model's gain dT/du has negative entries")
        self.gain_c_per_w = np.maximum(gains[0], 0.0)
        self.recurrence = mpc.recurrence(self.gain_c_per_w)
        self.horizon_steps = f
        # Idle LP solvers, the last used on top: a decision takes one (HiGHS is not thread-safe) and gives
        # it back, so the next one, in whichever thread, starts from the previous optimal basis. One per
        # thread instead made every decision thread's first solve cold (20-40 ms against 3 ms warm on a
        # loaded 2-core machine), the first few decisions after a champion's load among them.
        self._idle: list[mpc.LpSolver] = []
        self._idle_lock = threading.Lock()

    def free_response(self, history: ReadingsFrame, *, outdoor_temp_c, solar_w_m2, occupancy) -> np.ndarray:
        """(K,) predicted zone temperature (degC) with the HVAC off after the last row of ``history``."""
        return self.planner.free_response(history, outdoor_temp_c=outdoor_temp_c, solar_w_m2=solar_w_m2,
                                          occupancy=occupancy)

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
        problem = self.problem(history, **problem_kw)
        with self._idle_lock:
            solver = self._idle.pop() if self._idle else mpc.LpSolver()
        try:
            return solver.solve(problem, weights)
        finally:
            with self._idle_lock:
                self._idle.append(solver)


def optimality_gap(tp: TrainedPolicy, frame: ReadingsFrame, weights: mpc.MpcWeights, *, stride: int = 8,
                   max_windows: int = 96) -> dict[str, Any]:
    """How far the control law's plans are from the exact MPC's on the frozen model, on the test days.

    At every ``stride``-th test window, at most ``max_windows`` spread over the test days (a few seconds
    of LPs per training run; the served inputs: typical-day occupancy, the price signal)
    both plans are scored by the MPC's objective (:func:`service.control.mpc.objective`, ``weights``);
    ``ratio`` = the policy's objective / the optimum's, over windows whose optimum costs anything.
    Also the LP's solve time. Empty (``windows`` 0) for a model that is not affine.
    """
    tm, cfg = tp.model, tp.config
    mc, sc = tm.model_config, tm.scalers
    split = time_split(frame, tm.config.test_fraction, tm.config.val_fraction)
    rows = window_starts(frame, mc.history_steps, mc.horizon_steps, split.test_start, len(frame), stride)
    if len(rows) > max_windows:
        rows = rows[np.linspace(0, len(rows) - 1, max_windows).round().astype(int)]
    out: dict[str, Any] = {"windows": 0, "weights": asdict(weights)}
    if len(rows) == 0:
        return out
    w = tm.windows(frame, rows)
    gain = impulse_gain(tm, w.take(slice(0, 1)))
    other = impulse_gain(tm, w.take(slice(len(w) - 1, len(w))))
    scale = float(np.max(np.abs(gain)))
    if not scale > 0 or float(np.max(np.abs(gain - other))) > AFFINE_RTOL * scale:
        return {**out, "note": f"the {tm.kind} model is not affine in u: no exact MPC"}
    gain = np.maximum(gain, 0.0)
    rec = mpc.recurrence(gain)
    prob = typical_occupancy(frame, 0, split.test_start)
    w_in, upper_in, price = forecast_inputs(w, prob, cfg)
    u_policy, _ = tp.plan_windows(w_in, upper_in, price)  # (B, F) W
    free = tm.predict_windows(w_in.with_u(np.zeros_like(w.fut_u)))
    kv = tp.air_heat_capacity_j_m3k * cfg.airflow_max_m3s
    k = mc.horizon_steps
    ratios, extra, solve_ms = [], [], []
    solver = mpc.LpSolver()
    for i in range(len(w)):
        problem = mpc.MpcProblem(
            free_temp_c=free[i], gain_c_per_w=gain, zone_temp_c=float(sc.t_inv(w.hist_temp[i, -1])),
            occupied_upper_c=np.full(k, cfg.occupied_upper_c), unoccupied_upper_c=np.full(k, cfg.unoccupied_upper_c),
            occupancy_prob=np.clip(w_in.fut_int[i, :, 0], 0.0, 1.0), price=price[i], peak=price[i] > 1.0,
            max_cooling_w=kv * max(cfg.unoccupied_upper_c - cfg.supply_temp_c, 0.0), delivery_w_per_k=kv,
            supply_temp_c=cfg.supply_temp_c, lower_c=None if cfg.lower_c is None else np.full(k, cfg.lower_c),
            gain_recurrence=rec)
        best = solver.solve(problem, weights)
        solve_ms.append(1000.0 * best.solve_s)
        # The policy's plan as it would be served: what the airflow limit delivers along its own trajectory.
        c_pol = -u_policy[i]
        temp = problem.free_temp_c - gain @ c_pol
        before = np.concatenate([[problem.zone_temp_c], temp[:-1]])
        c_pol = np.minimum(c_pol, np.maximum(kv * (before - cfg.supply_temp_c), 0.0))
        cost = mpc.objective(problem, weights, c_pol)
        extra.append(cost - best.objective)
        if best.objective > 1e-3:
            ratios.append(cost / best.objective)
    r = np.asarray(ratios)
    return {
        **out, "windows": len(w), "stride_steps": stride,
        "ratio_median": float(np.median(r)) if len(r) else None,
        "ratio_p90": float(np.percentile(r, 90)) if len(r) else None,
        "extra_cost_mean": float(np.mean(extra)),
        "solve_ms_median": float(np.median(solve_ms)), "solve_ms_p99": float(np.percentile(solve_ms, 99)),
    }
