"""Exact MPC on an affine zone model: the cooling plan as a linear program (HiGHS through scipy).

ModNN's prediction is affine in the HVAC power with an input-independent Jacobian
(service.ml.models), so over the horizon

    T = T_free - G c,    G = dT/du (K, K), lower-triangular, >= 0,   c = -u >= 0 (cooling, W)

with ``T_free`` the prediction with the HVAC off. Every term of the control objective is then
linear or a convex piecewise-linear function of ``c``, and the optimum is found exactly:

    minimise   sum_k price_k * c_k dt / COP                       (energy cost, kWh electric x price)
             + demand_weight * P                                  (highest peak-window cooling, kW)
             + comfort_weight * sum_k dt * (w_k s_k + l_k w_k + r_k)  (degC*h of comfort slack)
    subject to T_k - s_k <= occupied_upper_k - margin             (s: slack above the occupied bound)
               T_k - r_k <= unoccupied_upper_k                    (r: above the bound when nobody is home)
               lower_k - l_k <= T_k                               (l: over-cooling)
               0 <= c_k <= max_cooling_w
               c_k <= k V_max (T_{k-1} - T_supply)               (what full airflow delivers at the zone's
                                                                  temperature: the actuator is an airflow)
               c_k <= P  for k in the peak window

``w_k`` is the probability that someone is home in step k (the typical day), so the comfort
term is the expected occupied violation the KPIs count. All slacks are >= 0. ``T_{k-1}`` of
the first step is the measured zone temperature; later ones are affine in ``c`` too.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import highspy
import numpy as np
from scipy import sparse

STEP_HOURS = 0.25  # one 15-minute step, h


@dataclass(frozen=True)
class MpcWeights:
    """The operator's trade-off: prices of energy, peak-window demand and comfort."""

    comfort_weight: float = 50.0  # cost per degC*h of expected occupied violation (price x kWh_el units)
    demand_weight: float = 0.0  # cost per kW of the highest planned cooling in the peak window
    comfort_margin_c: float = 0.3  # the plan aims this far below the occupied upper bound, degC
    cop: float = 3.0  # coefficient of performance: thermal -> electric power


@dataclass(frozen=True)
class MpcProblem:
    """One decision's horizon (K steps; arrays (K,), the Jacobian (K, K))."""

    free_temp_c: np.ndarray  # predicted zone temperature with the HVAC off, degC
    gain_c_per_w: np.ndarray  # dT_k / du_j (degC per W of heating), lower-triangular, >= 0
    zone_temp_c: float  # measured zone temperature at the decision point, degC
    occupied_upper_c: np.ndarray  # upper bound when someone is home, degC
    unoccupied_upper_c: np.ndarray  # upper bound otherwise, degC
    occupancy_prob: np.ndarray  # probability that someone is home, 0..1
    price: np.ndarray  # relative energy price
    peak: np.ndarray  # bool: the step is in the peak window
    max_cooling_w: float  # hard bound of the cooling power, W
    delivery_w_per_k: float  # rho * cp * V_max of the supply air: full airflow's cooling per K, W/K
    supply_temp_c: float  # supply air temperature, degC
    lower_c: np.ndarray | None = None  # lower bound (over-cooling), degC; None = none
    # The gain's recurrence (:func:`recurrence`) when the caller has it (it depends on the model only);
    # None: found here (about a millisecond), or the gain is written out densely.
    gain_recurrence: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def steps(self) -> int:
        return int(self.free_temp_c.shape[0])


@dataclass(frozen=True)
class MpcPlan:
    """The optimal plan and what it costs."""

    cooling_w: np.ndarray  # (K,) >= 0
    temp_c: np.ndarray  # (K,) predicted zone temperature under the plan
    objective: float  # the LP's optimum (cost units)
    solve_s: float  # wall time of the solve

    @property
    def hvac_power_w(self) -> np.ndarray:
        """The plan in the service's sign convention (negative = cooling)."""
        return -self.cooling_w


class MpcError(RuntimeError):
    """The solver did not return an optimal plan."""


def objective(problem: MpcProblem, weights: MpcWeights, cooling_w: np.ndarray) -> float:
    """The MPC objective of any plan ``cooling_w`` (K,) W (its slacks at their least): for the optimality
    gap of another controller's plan under the same model."""
    c = np.clip(np.asarray(cooling_w, dtype=float), 0.0, None)
    temp = problem.free_temp_c - problem.gain_c_per_w @ c
    dt = STEP_HOURS
    energy = float(np.sum(problem.price * c / 1000.0 * dt / weights.cop))
    demand = float(c[problem.peak].max() / 1000.0) if problem.peak.any() else 0.0
    over = np.maximum(temp - (problem.occupied_upper_c - weights.comfort_margin_c), 0.0)
    away = np.maximum(temp - problem.unoccupied_upper_c, 0.0)
    comfort = np.sum(problem.occupancy_prob * over + away) * dt
    if problem.lower_c is not None:
        comfort += np.sum(problem.occupancy_prob * np.maximum(problem.lower_c - temp, 0.0)) * dt
    return energy + weights.demand_weight * demand + weights.comfort_weight * float(comfort)


def recurrence(gain: np.ndarray, max_order: int = 3, rtol: float = 1e-7) -> tuple[np.ndarray, np.ndarray] | None:
    """The gain matrix as a linear recurrence, or None if it is not one.

    A lower-triangular Toeplitz ``gain`` (an LTI response, as ModNN's: ``(A^(k-j))_00 b``) of an n-state
    model is generated by ``y_k = sum_i a_i y_{k-i} + sum_i b_i c_{k-i}`` (Cayley-Hamilton), which makes
    the LP sparse: ~5 entries a row instead of up to K. Returns (a (n,), b (n,)) of the lowest order that
    reproduces the gain within ``rtol`` of its largest entry.
    """
    g = np.asarray(gain, dtype=float)
    k = g.shape[0]
    h = g[:, 0]
    scale = float(np.max(np.abs(h)))
    if scale == 0.0 or not np.isfinite(g).all():
        return None
    rows, cols = np.tril_indices(k)
    if np.max(np.abs(g[rows, cols] - h[rows - cols])) > rtol * scale or np.abs(np.triu(g, 1)).max() > 0:
        return None  # not a time-invariant response
    for n in range(1, min(max_order, k - 1) + 1):
        lagged = np.stack([h[n - i - 1 : k - i - 1] for i in range(n)], axis=1)  # (K - n, n): h_{m-1..m-n}
        a, *_ = np.linalg.lstsq(lagged, h[n:], rcond=None)
        b = np.array([h[i] - sum(a[j] * h[i - j - 1] for j in range(i)) for i in range(n)])
        impulse = _impulse(a, b, k)
        if np.max(np.abs(impulse - h)) <= rtol * scale:
            return a, b
    return None


def _impulse(a: np.ndarray, b: np.ndarray, k: int) -> np.ndarray:
    """The first ``k`` terms of the recurrence's response to a unit impulse."""
    out = np.zeros(k)
    for m in range(k):
        acc = b[m] if m < len(b) else 0.0
        for i in range(min(len(a), m)):
            acc += a[i] * out[m - i - 1]
        out[m] = acc
    return out


def solve(problem: MpcProblem, weights: MpcWeights) -> MpcPlan:
    """Solve the horizon's LP exactly (HiGHS); MpcError if it is not optimal.

    The variables are the cooling ``c`` and its temperature effect ``y = G c``, tied by the gain's
    recurrence (:func:`recurrence`) when it has one, else by ``y = G c`` written out densely.
    """
    t0 = time.perf_counter()
    k = problem.steps
    g = np.asarray(problem.gain_c_per_w, dtype=float)
    if g.shape != (k, k):
        raise ValueError(f"gain_c_per_w must be ({k}, {k}), got {g.shape}")
    t_free = np.asarray(problem.free_temp_c, dtype=float)
    dt = STEP_HOURS
    w_occ = np.clip(np.asarray(problem.occupancy_prob, dtype=float), 0.0, 1.0)
    has_lower = problem.lower_c is not None
    has_peak = bool(np.any(problem.peak)) and weights.demand_weight > 0
    # x = [c, y, s, r, l (if lower), P (if demand)]; blocks of K
    C, Y, S, R, L = (i * k for i in range(5))
    n = (5 if has_lower else 4) * k + (1 if has_peak else 0)
    p_col = n - 1
    cost = np.zeros(n)
    cost[C : C + k] = np.asarray(problem.price, dtype=float) * dt / 1000.0 / weights.cop
    cost[S : S + k] = weights.comfort_weight * dt * w_occ
    cost[R : R + k] = weights.comfort_weight * dt
    if has_lower:
        cost[L : L + k] = weights.comfort_weight * dt * w_occ
    if has_peak:
        cost[p_col] = weights.demand_weight / 1000.0

    idx = np.arange(k)
    # Equalities y = G c: by the recurrence y_k - sum a_i y_{k-i} - sum b_i c_{k-i} = 0, or densely.
    rec = problem.gain_recurrence if problem.gain_recurrence is not None else recurrence(g)
    er, ec, ev = [idx], [Y + idx], [np.ones(k)]
    if rec is not None:
        a, b = rec
        for i, ai in enumerate(a, start=1):
            er.append(idx[i:]), ec.append(Y + idx[i:] - i), ev.append(np.full(k - i, -ai))
        for i, bi in enumerate(b):
            er.append(idx[i:]), ec.append(C + idx[i:] - i), ev.append(np.full(k - i, -bi))
    else:
        rows, cols = np.nonzero(g)
        er.append(rows), ec.append(C + cols), ev.append(-g[rows, cols])
    a_eq = sparse.csr_matrix((np.concatenate(ev), (np.concatenate(er), np.concatenate(ec))), shape=(k, n))
    b_eq = np.zeros(k)

    ur, uc, uv, rhs = [], [], [], []
    row0 = 0

    def add(cols_vals: list[tuple[np.ndarray, np.ndarray, float | np.ndarray]], bound: np.ndarray, rows=None):
        nonlocal row0
        r = idx if rows is None else rows
        for offs, sub, val in cols_vals:
            ur.append(row0 + np.arange(len(r))[: len(sub)]), uc.append(offs + sub), uv.append(np.broadcast_to(val, len(sub)))
        rhs.append(bound)
        row0 += len(r)

    # T - s <= occupied_upper - margin, with T = T_free - y:  -y - s <= upper - margin - T_free
    add([(Y, idx, -1.0), (S, idx, -1.0)], np.asarray(problem.occupied_upper_c, float) - weights.comfort_margin_c - t_free)
    add([(Y, idx, -1.0), (R, idx, -1.0)], np.asarray(problem.unoccupied_upper_c, float) - t_free)
    if has_lower:  # lower - l <= T  ->  y - l <= T_free - lower
        add([(Y, idx, 1.0), (L, idx, -1.0)], t_free - np.asarray(problem.lower_c, float))
    # Delivery: c_k <= kV (T_{k-1} - T_supply), T_{-1} measured:  c_k + kV y_{k-1} <= kV (T_free_{k-1} - T_supply)
    kv = float(problem.delivery_w_per_k)
    before = np.concatenate([[problem.zone_temp_c], t_free[:-1]])
    ur.append(row0 + idx), uc.append(C + idx), uv.append(np.ones(k))
    ur.append(row0 + idx[1:]), uc.append(Y + idx[:-1]), uv.append(np.full(k - 1, kv))
    rhs.append(np.maximum(kv * (before - problem.supply_temp_c), 0.0))
    row0 += k
    if has_peak:  # c_k <= P in the peak window
        pk = np.flatnonzero(problem.peak)
        ur.append(row0 + np.arange(len(pk))), uc.append(C + pk), uv.append(np.ones(len(pk)))
        ur.append(row0 + np.arange(len(pk))), uc.append(np.full(len(pk), p_col)), uv.append(-np.ones(len(pk)))
        rhs.append(np.zeros(len(pk)))
        row0 += len(pk)
    a_ub = sparse.csr_matrix((np.concatenate(uv), (np.concatenate(ur), np.concatenate(uc))), shape=(row0, n))
    b_ub = np.concatenate(rhs)
    bounds = np.zeros((n, 2))
    bounds[:, 1] = np.inf
    bounds[C : C + k, 1] = max(float(problem.max_cooling_w), 0.0)
    bounds[Y : Y + k, 0] = -np.inf  # y = G c >= 0 follows from c >= 0 and G >= 0; left free for the solver
    x, value = _highs(cost, sparse.vstack([a_eq, a_ub], format="csc"),
                      np.concatenate([b_eq, np.full(len(b_ub), -np.inf)]), np.concatenate([b_eq, b_ub]), bounds)
    c = np.clip(x[C : C + k], 0.0, problem.max_cooling_w)
    return MpcPlan(cooling_w=c, temp_c=t_free - g @ c, objective=value, solve_s=time.perf_counter() - t0)


def _highs(cost: np.ndarray, a: sparse.csc_matrix, row_lo: np.ndarray, row_hi: np.ndarray,
           bounds: np.ndarray) -> tuple[np.ndarray, float]:
    """Solve min cost.x, row_lo <= A x <= row_hi, bounds[:, 0] <= x <= bounds[:, 1] with HiGHS's simplex."""
    h = highspy.Highs()
    h.setOptionValue("output_flag", False)
    h.setOptionValue("solver", "simplex")
    lp = highspy.HighsLp()
    lp.num_col_, lp.num_row_ = len(cost), a.shape[0]
    lp.col_cost_, lp.col_lower_, lp.col_upper_ = cost, bounds[:, 0], bounds[:, 1]
    lp.row_lower_, lp.row_upper_ = row_lo, row_hi
    lp.a_matrix_.format_ = highspy.MatrixFormat.kColwise
    lp.a_matrix_.start_, lp.a_matrix_.index_, lp.a_matrix_.value_ = a.indptr, a.indices, a.data
    h.passModel(lp)
    h.run()
    status = h.getModelStatus()
    if status != highspy.HighsModelStatus.kOptimal:
        # Seen once in a summer of decisions with a demand charge (status "Not Set": the simplex stopped
        # with an error): solve again from scratch with HiGHS's own choice of solver.
        h.clearSolver()
        h.setOptionValue("solver", "choose")
        h.run()
        status = h.getModelStatus()
    if status != highspy.HighsModelStatus.kOptimal:
        raise MpcError(f"the MPC's linear program was not solved: {h.modelStatusToString(status)}")
    return np.asarray(h.getSolution().col_value, dtype=float), float(h.getInfo().objective_function_value)
