"""The exact MPC's linear program against optima known by hand and by brute force."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from service.control import mpc


def _toeplitz(h: np.ndarray) -> np.ndarray:
    k = len(h)
    return np.array([[h[i - j] if j <= i else 0.0 for j in range(k)] for i in range(k)])


def _problem(free, gain, **kw) -> mpc.MpcProblem:
    k = len(free)
    base = dict(
        free_temp_c=np.asarray(free, float), gain_c_per_w=np.asarray(gain, float), zone_temp_c=float(free[0]),
        occupied_upper_c=np.full(k, 24.0), unoccupied_upper_c=np.full(k, 32.0), occupancy_prob=np.ones(k),
        price=np.ones(k), peak=np.zeros(k, bool), max_cooling_w=5000.0, delivery_w_per_k=1e6, supply_temp_c=13.0,
    )
    base.update(kw)
    return mpc.MpcProblem(**base)


def test_two_steps_without_slack_cool_just_enough():
    # T = T_free - G c with G = g [[1, 0], [a, 1]]: T0 <= 24 needs c0 >= 1/g, then T1 <= 24 needs
    # c1 >= (2 - a c0 g) / g. Cooling earlier than needed buys only a < 1 of a later watt: c0 = 1/g.
    g, a = 1e-3, 0.5
    p = _problem([25.0, 26.0], g * np.array([[1, 0], [a, 1]]))
    w = mpc.MpcWeights(comfort_weight=1e4, comfort_margin_c=0.0, cop=1.0)
    plan = mpc.solve(p, w)
    np.testing.assert_allclose(plan.cooling_w, [1 / g, (2 - a) / g], rtol=1e-7)
    np.testing.assert_allclose(plan.temp_c, [24.0, 24.0], atol=1e-7)
    assert plan.objective == pytest.approx((1 / g + (2 - a) / g) / 1000 * 0.25, rel=1e-7)


def test_a_high_later_price_pre_cools():
    # Step 1 costs 3x: a watt in step 0 saves a = 0.5 of a step-1 watt, worth 1.5 > 1, so the plan pre-cools
    # until step 1 needs nothing: c0 = 2 / (a g) (T0 = 25 - 4 = 21, above the lower bound 20).
    g, a = 1e-3, 0.5
    p = _problem([25.0, 26.0], g * np.array([[1, 0], [a, 1]]), price=np.array([1.0, 3.0]), lower_c=np.full(2, 20.0))
    plan = mpc.solve(p, mpc.MpcWeights(comfort_weight=1e4, comfort_margin_c=0.0, cop=1.0))
    np.testing.assert_allclose(plan.cooling_w, [2 / (a * g), 0.0], atol=1e-6)
    np.testing.assert_allclose(plan.temp_c, [21.0, 24.0], atol=1e-7)


def test_a_cheap_comfort_weight_leaves_the_violation():
    # Cooling 1 degC costs 1/g W = 1 kWh_el * 0.25 h; with a comfort weight below that price per degC*h the
    # optimum is to do nothing (and pay the slack), above it to cool.
    g = 1e-3
    p = _problem([25.0], g * np.ones((1, 1)))
    energy_per_c = (1 / g) / 1000 * 0.25  # cost of cooling one degree
    slack_per_c = 0.25  # degC*h of one degree over one step, times the weight
    off = mpc.solve(p, mpc.MpcWeights(comfort_weight=0.5 * energy_per_c / slack_per_c, comfort_margin_c=0, cop=1))
    on = mpc.solve(p, mpc.MpcWeights(comfort_weight=2.0 * energy_per_c / slack_per_c, comfort_margin_c=0, cop=1))
    assert off.cooling_w[0] == pytest.approx(0.0, abs=1e-6)
    assert on.cooling_w[0] == pytest.approx(1 / g, rel=1e-7)


def test_bounds_and_delivery_are_respected():
    # The delivery limit kV (T_prev - T_supply) binds: the comfort bound cannot be met and the slack pays.
    g = 1e-3
    h = g * 0.8 ** np.arange(6)
    gain = _toeplitz(h)
    free = np.linspace(28, 31, 6)
    kv = 100.0  # W/K: 1.4 kW at 27 degC
    p = _problem(free, gain, delivery_w_per_k=kv, max_cooling_w=1200.0, zone_temp_c=27.0)
    plan = mpc.solve(p, mpc.MpcWeights(comfort_weight=1e3))
    before = np.concatenate([[27.0], plan.temp_c[:-1]])
    assert np.all(plan.cooling_w >= -1e-9) and np.all(plan.cooling_w <= 1200.0 + 1e-6)
    assert np.all(plan.cooling_w <= kv * (before - 13.0) + 1e-6)
    assert plan.cooling_w.max() == pytest.approx(1200.0, rel=1e-6)  # the hard bound binds somewhere
    assert np.all(plan.temp_c > 24.0 - 0.3)  # infeasible comfort: slack, not a failure
    np.testing.assert_allclose(plan.temp_c, free - gain @ plan.cooling_w)


@pytest.mark.parametrize("seed", range(6))
def test_random_small_problems_match_brute_force(seed):
    rng = np.random.default_rng(seed)
    k = 3
    gain = _toeplitz(1e-3 * rng.uniform(0.3, 1.0) * rng.uniform(0.4, 0.95) ** np.arange(k))
    p = _problem(
        rng.uniform(23, 28, k), gain, zone_temp_c=float(rng.uniform(23, 28)),
        occupancy_prob=rng.uniform(0, 1, k), price=rng.choice([1.0, 3.0], k), peak=rng.random(k) < 0.5,
        max_cooling_w=2000.0, delivery_w_per_k=float(rng.uniform(80, 200)), lower_c=np.full(k, 20.0),
    )
    w = mpc.MpcWeights(comfort_weight=float(rng.uniform(1, 30)), demand_weight=float(rng.uniform(0, 2)))
    plan = mpc.solve(p, w)
    assert mpc.objective(p, w, plan.cooling_w) == pytest.approx(plan.objective, rel=1e-7, abs=1e-9)
    grid = np.linspace(0, 2000, 41)
    c = np.array(list(itertools.product(grid, repeat=k)))  # (N, k) every grid plan
    temp = p.free_temp_c[None] - c @ gain.T
    before = np.concatenate([np.full((len(c), 1), p.zone_temp_c), temp[:, :-1]], axis=1)
    feasible = np.all(c <= np.maximum(p.delivery_w_per_k * (before - 13.0), 0.0) + 1e-9, axis=1)
    dt = mpc.STEP_HOURS
    cost = (c * p.price).sum(1) / 1000 * dt / w.cop + w.demand_weight * np.where(p.peak, c, 0).max(1) / 1000
    over = np.maximum(temp - (p.occupied_upper_c - w.comfort_margin_c), 0) * p.occupancy_prob
    over += np.maximum(temp - p.unoccupied_upper_c, 0) + np.maximum(20.0 - temp, 0) * p.occupancy_prob
    cost += w.comfort_weight * over.sum(1) * dt
    best = float(cost[feasible].min())
    assert mpc.objective(p, w, c[feasible][np.argmin(cost[feasible])]) == pytest.approx(best)  # same objective
    assert plan.objective <= best + 1e-9  # no feasible grid plan beats the optimum
    assert best - plan.objective < 0.1 * max(best, 1e-3)  # and the grid comes close to it


def test_recurrence_of_a_two_state_response_and_none_otherwise():
    a_mat = np.array([[0.6, 0.3], [0.05, 0.9]])
    x, h = np.array([1e-3, 0.0]), []
    for _ in range(96):
        h.append(x[0])
        x = a_mat @ x
    gain = _toeplitz(np.array(h))
    rec = mpc.recurrence(gain)
    assert rec is not None and len(rec[0]) == 2
    np.testing.assert_allclose(rec[0], [np.trace(a_mat), -np.linalg.det(a_mat)], rtol=1e-6)
    varying = gain.copy()
    varying[50, 10] *= 1.5  # not time-invariant
    assert mpc.recurrence(varying) is None
    # Sparse (recurrence) and dense forms give the same optimum.
    free = 25 + 2 * np.sin(np.arange(96) / 96 * 2 * np.pi)
    prob = np.clip(np.sin(np.arange(96) / 96 * 2 * np.pi), 0, 1)
    kw = dict(occupancy_prob=prob, price=np.where((np.arange(96) > 40) & (np.arange(96) < 52), 3.0, 1.0),
              delivery_w_per_k=160.0, max_cooling_w=3000.0, lower_c=np.full(96, 20.0))
    kw["peak"] = kw["price"] > 1
    w = mpc.MpcWeights(demand_weight=3.0)
    sparse_plan = mpc.solve(_problem(free, gain, **kw), w)
    dense_gain = gain * (1 + 1e-6 * np.tril(np.ones((96, 96))) * np.arange(96)[None, :])  # not Toeplitz
    assert mpc.recurrence(dense_gain) is None
    dense_plan = mpc.solve(_problem(free, dense_gain, **kw), w)
    assert sparse_plan.objective == pytest.approx(dense_plan.objective, rel=1e-3)


def _two_state_gain(k: int = 96) -> np.ndarray:
    a_mat = np.array([[0.6, 0.3], [0.05, 0.9]])
    x, h = np.array([1e-3, 0.0]), []
    for _ in range(k):
        h.append(x[0])
        x = a_mat @ x
    return _toeplitz(np.array(h))


def test_recurrence_ignores_rounding_noise_above_the_diagonal():
    # A gain from impulse differences has ~1e-18 above the diagonal, not exact zeros.
    gain = _two_state_gain()
    noisy = gain + np.triu(np.full(gain.shape, 3e-18), 1)
    assert mpc.recurrence(noisy) is not None
    acausal = gain + np.triu(np.full(gain.shape, 1e-5), 1)
    assert mpc.recurrence(acausal) is None


def test_a_reused_solver_gives_the_fresh_optimum_decision_after_decision():
    # Consecutive decisions: the zone, the free response, occupancy and the peak window move; the matrix stays.
    gain, k = _two_state_gain(), 96
    rng = np.random.default_rng(3)
    solver = mpc.LpSolver()
    for w in (mpc.MpcWeights(), mpc.MpcWeights(demand_weight=3.0)):
        for step in range(12):
            hours = (np.arange(k) + 4 * step) % 96
            price = np.where((hours >= 60) & (hours < 72), 3.0, 1.0)
            free = 24 + 3 * np.sin(hours / 96 * 2 * np.pi) + rng.normal(0, 0.2, k)
            p = _problem(free, gain, occupancy_prob=rng.uniform(0, 1, k), price=price, peak=price > 1,
                         delivery_w_per_k=160.0, max_cooling_w=3000.0, lower_c=np.full(k, 20.0),
                         zone_temp_c=float(free[0] + rng.normal(0, 0.3)), gain_recurrence=mpc.recurrence(gain))
            fresh, reused = mpc.solve(p, w), solver.solve(p, w)
            assert reused.objective == pytest.approx(fresh.objective, rel=1e-7, abs=1e-9)
            assert mpc.objective(p, w, reused.cooling_w) == pytest.approx(fresh.objective, rel=1e-6, abs=1e-6)
    assert solver.warm_solves >= 20  # all but the first solve of each weight's structure


def test_a_reused_solver_follows_a_change_of_any_one_part():
    # The kept model is given only the costs and bounds that changed: a change of the column bounds alone
    # (the cooling limit), of the costs alone (the price), of the row bounds alone (the free response),
    # or none, each gives the fresh optimum.
    gain, k = _two_state_gain(), 96
    rng = np.random.default_rng(5)
    hours = np.arange(k)
    base = {"free": 24 + 3 * np.sin(hours / 96 * 2 * np.pi), "price": np.where((hours >= 60) & (hours < 72), 3.0, 1.0),
            "max_cooling_w": 3000.0}
    solver = mpc.LpSolver()
    w = mpc.MpcWeights(demand_weight=2.0)
    for step in range(16):
        part = ("max_cooling_w", "price", "free", None)[step % 4]
        if part == "max_cooling_w":
            base[part] = float(rng.uniform(800.0, 3000.0))
        elif part == "price":
            base[part] = base[part] * rng.uniform(0.5, 1.5, k)
        elif part == "free":
            base[part] = base[part] + rng.normal(0, 0.5, k)
        p = _problem(base["free"], gain, occupancy_prob=np.full(k, 0.8), price=base["price"], peak=hours >= 60,
                     delivery_w_per_k=160.0, max_cooling_w=base["max_cooling_w"], zone_temp_c=float(base["free"][0]),
                     gain_recurrence=mpc.recurrence(gain))
        fresh, reused = mpc.solve(p, w), solver.solve(p, w)
        assert reused.objective == pytest.approx(fresh.objective, rel=1e-7, abs=1e-9), part
        assert reused.cooling_w.max() <= base["max_cooling_w"] + 1e-6, part
    assert solver.warm_solves == 15
