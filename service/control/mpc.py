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
from collections.abc import Callable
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
    # Entries above the diagonal are rounding noise of the impulse differences (~1e-18) in a causal model.
    if np.max(np.abs(g[rows, cols] - h[rows - cols])) > rtol * scale or np.abs(np.triu(g, 1)).max() > rtol * scale:
        return None  # not a time-invariant (causal) response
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
    A new HiGHS model each call; :class:`LpSolver` keeps one between decisions.
    """
    return LpSolver(reuse=False).solve(problem, weights)


@dataclass
class _Lp:
    """One LP's data: the constraint matrix's structure key, and what changes from decision to decision."""

    key: tuple
    n: int
    cost: np.ndarray
    row_lo: np.ndarray
    row_hi: np.ndarray
    col_lo: np.ndarray
    col_hi: np.ndarray
    matrix: Callable[[], sparse.csc_matrix]  # built only when the structure is new


def _build(problem: MpcProblem, weights: MpcWeights) -> _Lp:
    k = problem.steps
    g = np.asarray(problem.gain_c_per_w, dtype=float)
    if g.shape != (k, k):
        raise ValueError(f"gain_c_per_w must be ({k}, {k}), got {g.shape}")
    t_free = np.asarray(problem.free_temp_c, dtype=float)
    dt = STEP_HOURS
    w_occ = np.clip(np.asarray(problem.occupancy_prob, dtype=float), 0.0, 1.0)
    has_lower = problem.lower_c is not None
    peak = np.asarray(problem.peak, dtype=bool)
    has_peak = bool(np.any(peak)) and weights.demand_weight > 0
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
    rec = problem.gain_recurrence if problem.gain_recurrence is not None else recurrence(g)
    kv = float(problem.delivery_w_per_k)

    # Row bounds: k equalities (y = G c), then T - s <= occupied - margin, T - r <= unoccupied,
    # lower - l <= T (if lower), delivery, c_k <= P (if demand: a row per step, bounded in the peak window
    # only, so that the matrix does not move with the window); all "<=" rows.
    before = np.concatenate([[problem.zone_temp_c], t_free[:-1]])
    ub = [np.asarray(problem.occupied_upper_c, float) - weights.comfort_margin_c - t_free,
          np.asarray(problem.unoccupied_upper_c, float) - t_free]
    if has_lower:
        ub.append(t_free - np.asarray(problem.lower_c, float))
    ub.append(np.maximum(kv * (before - problem.supply_temp_c), 0.0))
    if has_peak:
        ub.append(np.where(peak, 0.0, np.inf))
    b_ub = np.concatenate(ub)
    row_lo = np.concatenate([np.zeros(k), np.full(len(b_ub), -np.inf)])
    row_hi = np.concatenate([np.zeros(k), b_ub])
    col_lo, col_hi = np.zeros(n), np.full(n, np.inf)
    col_hi[C : C + k] = max(float(problem.max_cooling_w), 0.0)
    col_lo[Y : Y + k] = -np.inf  # y = G c >= 0 follows from c >= 0 and G >= 0; left free for the solver
    structure = (rec[0].tobytes(), rec[1].tobytes()) if rec is not None else (g.tobytes(),)
    key = (k, n, has_lower, kv, *structure)

    def matrix() -> sparse.csc_matrix:
        idx = np.arange(k)
        # Equalities y = G c: by the recurrence y_k - sum a_i y_{k-i} - sum b_i c_{k-i} = 0, or densely.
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
        row0 = k

        def block(*entries: tuple[np.ndarray, np.ndarray, float | np.ndarray], size: int = k) -> None:
            nonlocal row0
            for r, c, v in entries:
                er.append(row0 + r), ec.append(c), ev.append(np.broadcast_to(v, len(r)))
            row0 += size

        block((idx, Y + idx, -1.0), (idx, S + idx, -1.0))  # -y - s <= upper - margin - T_free
        block((idx, Y + idx, -1.0), (idx, R + idx, -1.0))
        if has_lower:  # y - l <= T_free - lower
            block((idx, Y + idx, 1.0), (idx, L + idx, -1.0))
        # Delivery: c_k <= kV (T_{k-1} - T_supply), T_{-1} measured:  c_k + kV y_{k-1} <= kV (T_free_{k-1} - T_supply)
        block((idx, C + idx, 1.0), (idx[1:], Y + idx[:-1], kv))
        if has_peak:  # c_k - P <= 0 in the peak window (no bound elsewhere)
            block((idx, C + idx, 1.0), (idx, np.full(k, p_col), -1.0))
        return sparse.csc_matrix((np.concatenate(ev), (np.concatenate(er), np.concatenate(ec))), shape=(row0, n))

    return _Lp(key, n, cost, row_lo, row_hi, col_lo, col_hi, matrix)


class LpSolver:
    """Solves decisions' LPs, keeping the HiGHS model between them when ``reuse``.

    The constraint matrix depends on the model and the building only (the gain, the airflow limit,
    the peak window): consecutive decisions change the costs and the bounds, and the simplex starts
    from the previous optimal basis. Not thread-safe: one per thread.
    """

    def __init__(self, reuse: bool = True) -> None:
        self.reuse = reuse
        self._h: highspy.Highs | None = None
        self._key: tuple | None = None
        # The costs and bounds the kept model holds (cost, col_lo, col_hi, row_lo, row_hi): a decision
        # passes HiGHS only those that changed (the column bounds hardly ever do; ~50 us a change).
        self._data: tuple[np.ndarray, ...] = ()
        self.warm_solves = 0  # solves that started from the previous basis

    def solve(self, problem: MpcProblem, weights: MpcWeights) -> MpcPlan:
        """Solve ``problem`` (see :func:`solve`); MpcError if it is not optimal."""
        t0 = time.perf_counter()
        lp = _build(problem, weights)
        x, value = self._run(lp)
        k = problem.steps
        c = np.clip(x[:k], 0.0, problem.max_cooling_w)
        temp = np.asarray(problem.free_temp_c, dtype=float) - np.asarray(problem.gain_c_per_w, dtype=float) @ c
        return MpcPlan(cooling_w=c, temp_c=temp, objective=value, solve_s=time.perf_counter() - t0)

    def _run(self, lp: _Lp) -> tuple[np.ndarray, float]:
        h = self._h
        data = (lp.cost, lp.col_lo, lp.col_hi, lp.row_lo, lp.row_hi)
        if self.reuse and h is not None and lp.key == self._key:
            cost, col_lo, col_hi, row_lo, row_hi = self._data
            cols = np.arange(lp.n, dtype=np.int32)
            if not np.array_equal(lp.cost, cost):
                h.changeColsCost(lp.n, cols, lp.cost)
            if not (np.array_equal(lp.col_lo, col_lo) and np.array_equal(lp.col_hi, col_hi)):
                h.changeColsBounds(lp.n, cols, lp.col_lo, lp.col_hi)
            if not (np.array_equal(lp.row_lo, row_lo) and np.array_equal(lp.row_hi, row_hi)):
                h.changeRowsBounds(len(lp.row_lo), np.arange(len(lp.row_lo), dtype=np.int32), lp.row_lo, lp.row_hi)
            self._data = data
            h.run()
            if h.getModelStatus() == highspy.HighsModelStatus.kOptimal:
                self.warm_solves += 1
                return np.asarray(h.getSolution().col_value, dtype=float), float(h.getInfo().objective_function_value)
        self._h, self._key = None, None
        h = _new_highs(lp)
        h.run()
        if h.getModelStatus() != highspy.HighsModelStatus.kOptimal:
            # Seen once in a summer of decisions with a demand charge (status "Not Set": the simplex stopped
            # with an error): solve again from scratch with HiGHS's own choice of solver.
            h.clearSolver()
            h.setOptionValue("solver", "choose")
            h.run()
            status = h.getModelStatus()
            if status != highspy.HighsModelStatus.kOptimal:
                raise MpcError(f"the MPC's linear program was not solved: {h.modelStatusToString(status)}")
            h.setOptionValue("solver", "simplex")
        if self.reuse:
            self._h, self._key, self._data = h, lp.key, data
        return np.asarray(h.getSolution().col_value, dtype=float), float(h.getInfo().objective_function_value)


def _new_highs(lp: _Lp) -> highspy.Highs:
    """A HiGHS instance holding ``lp`` (min cost.x, row bounds, column bounds), simplex, quiet."""
    a = lp.matrix()
    h = highspy.Highs()
    h.setOptionValue("output_flag", False)
    h.setOptionValue("solver", "simplex")
    model = highspy.HighsLp()
    model.num_col_, model.num_row_ = lp.n, a.shape[0]
    model.col_cost_, model.col_lower_, model.col_upper_ = lp.cost, lp.col_lo, lp.col_hi
    model.row_lower_, model.row_upper_ = lp.row_lo, lp.row_hi
    model.a_matrix_.format_ = highspy.MatrixFormat.kColwise
    model.a_matrix_.start_, model.a_matrix_.index_, model.a_matrix_.value_ = a.indptr, a.indices, a.data
    h.passModel(model)
    return h
