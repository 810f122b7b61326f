"""Control law against the frozen ModNN: bounds by construction, loss decreases, beats doing nothing."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from service.ml.data import build_features, make_windows, window_starts
from service.ml.policy import (
    PolicyConfig,
    PolicyError,
    comfort_and_price,
    load_policy,
    policy_inputs,
    train_policy,
)


@pytest.fixture(scope="module")
def policy(trained_modnn, rc_frame):
    return train_policy(trained_modnn, rc_frame, PolicyConfig(epochs=12, max_train_seconds=15.0, n_augment=1))


def test_loss_decreases_and_history(policy):
    h = policy.history
    assert len(h) >= 2 and h[-1]["train_loss"] < h[0]["train_loss"]


def test_bounds_hold_for_any_input(policy, rc_frame):
    u_max = policy.u_max_w
    tm = policy.model
    rows = window_starts(rc_frame, 48, 96, stride=7)
    w = make_windows(build_features(rc_frame, tm.scalers), rows, 48, 96)
    u, t = policy.plan_windows(w)
    assert u.shape == (len(rows), 96) and t.shape == u.shape
    assert (u <= 0).all() and (u >= -u_max).all()
    # Adversarial inputs: huge, random, extreme bands and prices.
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(64, policy.net.net[0].in_features, generator=gen) * 1e3
    frac = policy.net(x).detach().numpy()
    assert (frac >= 0).all() and (frac <= 1).all()
    u2, _ = policy.plan_windows(w.take(slice(0, 3)), upper_c=np.full(96, 15.0), price=np.full(96, 100.0))
    assert (u2 <= 0).all() and (u2 >= -u_max).all()


def test_beats_doing_nothing_on_violation(policy):
    ev = policy.evaluation
    assert ev["days"] >= 1
    assert ev["policy"]["violation_ch"] < ev["off"]["violation_ch"]
    assert {"violation_ch", "peak_mean_cooling_w", "cooling_kwh"} <= ev["baseline"].keys()


def test_plan_roundtrip_and_prediction(policy, rc_frame):
    t0 = 500
    fut = slice(t0 + 1, t0 + 97)
    kw = dict(outdoor_temp_c=rc_frame.outdoor_temp_c[fut], solar_w_m2=rc_frame.solar_w_m2[fut],
              occupancy=rc_frame.occupancy[fut])
    u, t = policy.plan(rc_frame.slice(0, t0 + 1), **kw)
    assert u.shape == (96,) and t.shape == (96,)
    np.testing.assert_allclose(t, policy.model.predict(rc_frame.slice(0, t0 + 1), hvac_power_w=u, **kw), atol=1e-9)
    back = load_policy(policy.to_bytes())
    u2, t2 = back.plan(rc_frame.slice(0, t0 + 1), **kw)
    np.testing.assert_allclose(u2, u, rtol=1e-6)
    assert back.evaluation == policy.evaluation
    with pytest.raises(PolicyError):
        load_policy(b"not a policy")


def test_comfort_band_and_peak_price(rc_frame, trained_modnn):
    cfg = PolicyConfig()
    w = trained_modnn.windows(rc_frame, np.array([47]))  # decision at 12:00 local
    assert rc_frame.local_hour()[47] == 12.0
    up, pr = comfort_and_price(w, cfg)
    starts = (12.0 + 0.25 * np.arange(96)) % 24  # interval start hours of the horizon
    np.testing.assert_array_equal(pr[0], np.where((starts >= 15) & (starts < 18), 3.0, 1.0))
    occ = w.fut_int[0, :, 0] > 0
    np.testing.assert_array_equal(up[0], np.where(occ, 24.0, 32.0))
    x = policy_inputs(w, up, pr, cfg, 20.0, 10.0)
    assert x.shape == (1, 2 * 48 + 5 * 96 + 2)


def test_forecast_inputs_are_the_served_ones(rc_frame, trained_modnn):
    """Training/evaluation inputs built like decisions._horizon_inputs: typical day, conservative mask, expected occupancy."""
    from service.control import forecast as fc
    from service.ml.policy import forecast_inputs, typical_occupancy

    cfg = PolicyConfig()
    prob = typical_occupancy(rc_frame, 0, len(rc_frame))
    assert prob.shape == (96,) and np.nanmax(prob) <= 1.0
    w = trained_modnn.windows(rc_frame, np.array([47]))  # decision at 12:00 local: first step starts 12:00
    w_in, up, pr = forecast_inputs(w, prob, cfg)
    slots = (48 + np.arange(96)) % 96
    mask = fc.occupied_mask(prob, slots)
    np.testing.assert_array_equal(up[0], np.where(mask, 24.0, 32.0))
    np.testing.assert_allclose(w_in.fut_int[0, :, 0], np.nan_to_num(prob[slots], nan=1.0))
    np.testing.assert_array_equal(pr, comfort_and_price(w, cfg)[1])
    np.testing.assert_array_equal(w.fut_int[..., 1:], w_in.fut_int[..., 1:])  # time features untouched


def test_loss_has_a_linear_energy_term():
    from service.ml.policy import policy_loss

    cfg = PolicyConfig(w_energy=1.0, w_energy_linear=2.0, lower_c=None)
    u = torch.full((1, 4), -3000.0)  # 3 kW at COP 3 -> 1 (price 1) and 3 (price 3)
    price = torch.tensor([[1.0, 1.0, 3.0, 3.0]])
    loss = policy_loss(u, torch.full((1, 4), 20.0), torch.full((1, 4), 24.0), price, cfg)
    assert float(loss) == pytest.approx((1 + 1 + 9 + 9) / 4 + 2.0 * (1 + 1 + 3 + 3) / 4)


def test_actuator_penalty_charges_cooling_the_airflow_cannot_deliver():
    from service.ml.policy import deliverable_cooling_w, policy_loss

    cfg = PolicyConfig(w_energy=0.0, w_energy_linear=0.0, w_comfort=0.0, lower_c=None, w_actuator=10.0,
                       air_heat_capacity_j_m3k=1000.0, airflow_max_m3s=0.1, supply_temp_c=13.0)
    # zone at 23 degC: full airflow delivers 1000 * 0.1 * 10 = 1 kW; the second step starts at 18 degC (0.5 kW)
    assert deliverable_cooling_w(np.array([23.0, 18.0, 10.0]), cfg).tolist() == [1000.0, 500.0, 0.0]
    temps = torch.tensor([[18.0, 18.0]])
    t0 = torch.tensor([23.0])
    ok = policy_loss(torch.tensor([[-1000.0, -500.0]]), temps, torch.full((1, 2), 24.0), torch.ones(1, 2), cfg, t0)
    assert float(ok) == 0.0
    over = policy_loss(torch.tensor([[-2000.0, -500.0]]), temps, torch.full((1, 2), 24.0), torch.ones(1, 2), cfg, t0)
    assert float(over) == pytest.approx(10.0 * (1.0**2 + 0.0) / 2)
    # without the starting temperature the term is off (the paper's loss alone)
    assert float(policy_loss(torch.tensor([[-2000.0, -500.0]]), temps, torch.full((1, 2), 24.0), torch.ones(1, 2),
                             cfg)) == 0.0


def test_training_fits_the_air_conversion_and_bounds_from_the_readings(policy, rc_frame):
    # rc_fake delivers rho * cp = 1206 J/(m3 K) of supply air; the policy stores the estimate and its
    # hard bound is the delivery at full airflow into a zone at the unoccupied bound
    k = policy.config.air_heat_capacity_j_m3k
    assert k is not None and abs(k - 1.2 * 1005.0) / 1206.0 < 0.1
    assert policy.air_heat_capacity_j_m3k == k
    cfg = policy.config
    assert policy.u_max_w >= k * cfg.airflow_max_m3s * (cfg.unoccupied_upper_c - cfg.supply_temp_c) - 1e-6
    assert load_policy(policy.to_bytes()).config.air_heat_capacity_j_m3k == k


def test_optimality_gap_against_the_exact_mpc(policy, rc_frame, trained_lstm):
    from service.control.mpc import MpcWeights
    from service.ml.mpc_planner import optimality_gap
    from service.ml.policy import TrainedPolicy

    gap = optimality_gap(policy, rc_frame, MpcWeights(), stride=16)
    assert gap["windows"] > 0
    # The optimum is the least objective of any plan: no window has the policy cheaper than it.
    assert gap["ratio_median"] >= 1.0 - 1e-6 and gap["ratio_p90"] >= gap["ratio_median"]
    assert gap["extra_cost_mean"] >= -1e-6
    assert gap["solve_ms_median"] > 0
    # The LSTM has no constant Jacobian: no exact MPC, said so.
    lstm_policy = TrainedPolicy(net=policy.net, model=trained_lstm, config=policy.config, history=[], evaluation={})
    none = optimality_gap(lstm_policy, rc_frame, MpcWeights(), stride=16)
    assert none["windows"] == 0 and "not affine" in none["note"]


def test_warm_start_fine_tunes_the_champions_control_law(policy, trained_modnn, rc_frame):
    cfg = PolicyConfig(epochs=12, fine_tune_steps=None, fine_tune_epochs=2, n_augment=1)  # by epochs
    warm = train_policy(trained_modnn, rc_frame, cfg, init=policy)
    assert len(warm.history) == 2
    assert warm.history[0]["val_loss"] <= policy.history[0]["val_loss"]  # it starts where the champion ended


@pytest.mark.parametrize("days", [10, 16])
def test_policy_fine_tune_stops_at_its_step_budget_on_a_bounded_pool(policy, trained_modnn, days, monkeypatch):
    # Whatever the days, the same 5 gradient updates (validation every 2) on a pool of at most
    # fine_tune_windows training windows (and their augmented copies): the frozen model's set-up on the
    # pool does not grow with the data either.
    from service.ml import policy as policy_mod
    from tests.ml.rc_fake import simulate

    frame = simulate(days=days, seed=3)
    sizes, steps = [], [0]
    frozen, adam_step = policy_mod._Frozen, torch.optim.Adam.step

    def sized(tm, w):
        sizes.append(len(w))
        return frozen(tm, w)

    def counting(self, *a, **kw):
        steps[0] += 1
        return adam_step(self, *a, **kw)

    monkeypatch.setattr(policy_mod, "_Frozen", sized)
    monkeypatch.setattr(torch.optim.Adam, "step", counting)
    cfg = PolicyConfig(fine_tune_steps=5, fine_tune_eval_steps=2, fine_tune_windows=40, n_augment=1, batch_size=16)
    warm = train_policy(trained_modnn, frame, cfg, init=policy)
    assert steps[0] == 5 and warm.evaluation["steps"] == 5
    assert [h["steps"] for h in warm.history] == [2, 4, 5]
    assert sizes[0] == 2 * 40  # the pool and its one augmented copy (then the validation windows)


def test_closed_loop_evaluation_on_the_newest_test_days(policy):
    import dataclasses

    from service.ml.policy import evaluate_policy
    from tests.ml.rc_fake import simulate

    frame = simulate(days=24, seed=3)  # 4-5 test days, at least two of them complete days with a horizon after
    every = evaluate_policy(dataclasses.replace(policy, config=dataclasses.replace(policy.config, eval_days=None)),
                            frame)
    one = evaluate_policy(dataclasses.replace(policy, config=dataclasses.replace(policy.config, eval_days=1)),
                          frame)
    assert every["days"] >= 2 and one["days"] == 1
    assert one["policy"]["cooling_kwh"] <= every["policy"]["cooling_kwh"]
