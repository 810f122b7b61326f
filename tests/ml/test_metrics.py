"""MMD against the closed form for two Gaussians; TRV on a hand-built model that responds wrongly; accuracy."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import nn

from service.ml import metrics as M
from service.ml.data import STEP_HOURS, Scalers, build_features, make_windows, window_starts
from tests.ml.rc_fake import simulate


@pytest.mark.parametrize("mu1, s1, mu2, s2, d", [
    (0.0, 1.0, 0.0, 1.0, 2),
    (0.0, 1.0, 1.0, 1.0, 2),
    (0.0, 0.5, 0.5, 1.5, 2),
    (0.3, 1.0, -0.4, 0.7, 1),
])
def test_mmd_matches_closed_form(mu1, s1, mu2, s2, d):
    exact = M.mmd_closed_form_gaussians(np.full(d, mu1), s1, np.full(d, mu2), s2, sigma=1.0)
    n, ests = 1500, []
    for seed in range(4):
        rng = np.random.default_rng(seed)
        p = mu1 + s1 * rng.standard_normal((n, d))
        q = mu2 + s2 * rng.standard_normal((n, d))
        ests.append(M.mmd_gaussian(p, q, sigma=1.0, unbiased=True))
    est = float(np.mean(ests))
    # Measured spread of one estimate at n = 1500: <= 0.014 for P != Q (an O(1/sqrt(n)) U-statistic),
    # so the mean of 4 has std <= 0.007: 3 sigma; for P = Q the spread is O(1/n).
    assert est == pytest.approx(exact, abs=0.02 if exact > 0 else 2e-3)
    if exact == 0.0:
        # The biased V-statistic is positive (~2 (1 - E k(x, x')) / n), the unbiased one is not.
        assert M.mmd_gaussian(p, q, unbiased=False) > abs(ests[-1])


def test_closed_form_bandwidth():
    # Far apart means: MMD^2 -> the two self terms.
    far = M.mmd_closed_form_gaussians([0.0], 1.0, [1e3], 1.0, sigma=2.0)
    assert far == pytest.approx(2 * math.sqrt(4 / (4 + 2)))


def test_standardised_mmd_scale_invariant():
    rng = np.random.default_rng(1)
    p = rng.standard_normal((800, 2)) * [1000.0, 0.1]
    q = rng.standard_normal((800, 2)) * [1000.0, 0.1] + [500.0, 0.0]
    a, _, _ = M.standardised_mmd(p, q, np.random.default_rng(0))
    b, _, _ = M.standardised_mmd(p * [1e-3, 10], q * [1e-3, 10], np.random.default_rng(0))
    assert a == pytest.approx(b, rel=1e-9) and a > 0.1


class WrongWayModel(nn.Module):
    """T_k = T0 - g * sum_{j<=k} u_j: cooling (u < 0) heats the zone (the LSTM failure mode of the paper)."""

    def __init__(self, g: float):
        super().__init__()
        self.g = g

    def forward(self, hist_ext, hist_int, hist_temp, hist_u, fut_ext, fut_int, fut_u):
        return hist_temp[:, -1:] - self.g * torch.cumsum(fut_u, dim=1)


def _windows(n=5, f=8):
    fr = simulate(days=2, seed=0)
    sc = Scalers.fit(fr)
    w = make_windows(build_features(fr, sc), window_starts(fr, 4, f)[:n], 4, f)
    return w, sc


def test_trv_positive_for_wrong_response_with_exact_value():
    w, sc = _windows()
    w = w.with_u(np.full(w.fut_u.shape, -0.5))  # recorded: half cooling everywhere
    g = 0.01
    r = M.trv(M.as_float64(WrongWayModel(g)), w, sc)
    b, f = w.fut_u.shape
    k = np.arange(1, f + 1)
    # HVAC off (u = 0): T_off - T_orig = -g * 0.5 * k  -> TRV+ adds g * 0.5 * k per step.
    plus = b * np.sum(g * 0.5 * k) * sc.temp_scale_c * STEP_HOURS
    # Max cooling u = -max_cooling/u_scale: T_max - T_orig = g * (umax - 0.5) * k.
    umax = sc.u(sc.max_cooling_w)
    minus = b * np.sum(g * (umax - 0.5) * k) * sc.temp_scale_c * STEP_HOURS
    assert r["trv_plus_ch"] == pytest.approx(plus) and r["trv_plus_ch"] > 0
    assert r["trv_minus_ch"] == pytest.approx(minus) and r["trv_minus_ch"] > 0
    assert r["trv_plus_ch_per_window"] == pytest.approx(plus / b)
    # The right-way model has none.
    right = M.trv(M.as_float64(WrongWayModel(-g)), w, sc)
    assert right["trv_plus_ch"] == 0.0 and right["trv_minus_ch"] == 0.0


def test_trv_scenarios_never_invert_the_recorded_u():
    w, sc = _windows()
    w = w.with_u(np.linspace(-2.0, 0.5, w.fut_u.size).reshape(w.fut_u.shape))  # beyond max cooling, and heating
    off, mx = M.trv_scenarios(w, sc)
    assert (off >= w.fut_u).all() and (off >= 0).all()
    assert (mx <= w.fut_u).all() and (mx <= -sc.u(sc.max_cooling_w)).all()


def test_jacobian_of_wrong_model_is_negative_lower_triangle():
    w, sc = _windows(n=1)
    j = M.jacobian_dT_du(WrongWayModel(0.01), w, sc)
    f = w.fut_u.shape[1]
    expected = -0.01 * sc.temp_scale_c / sc.u_scale_w * 1000.0
    np.testing.assert_allclose(j, np.tril(np.full((f, f), expected)))


def test_accuracy():
    meas = np.array([[20.0, 25.0]])
    pred = np.array([[21.0, 24.0]])
    a = M.accuracy(pred, meas)
    assert a["mae_c"] == 1.0 and a["rmse_c"] == 1.0
    assert a["mape_pct"] == pytest.approx(100 * (1 / 20 + 1 / 25) / 2)
    assert a["mae_last_step_c"] == 1.0


def test_measured_pairs_respect_segments():
    t = np.array([20.0, 21.0, 23.0, 10.0, 11.0])
    u = np.array([0.0, -1.0, -1.0, 5.0, 4.0])
    q = M.measured_pairs(t, u, [(0, 3), (3, 5)])
    np.testing.assert_allclose(q, [[-1.0, 1.0], [0.0, 2.0], [-1.0, 1.0]])


@pytest.mark.parametrize("kind", ["modnn", "lstm"])
@pytest.mark.parametrize("shard_threads", [1, 2])
def test_predictions_under_several_hvac_sequences_are_each_ones_own(rc_frame, kind, shard_threads):
    # predict_scaled_many runs ModNN's part without u (ModNN.encode) once for all the sequences: the
    # same numbers as one prediction per sequence, for any batch size and shard count.
    from service.ml import shards
    from service.ml.models import ModelConfig, build_model
    from service.ml.train import prepare
    from tests.ml.conftest import small_cfg

    cfg = small_cfg()
    prep = prepare(rc_frame, cfg)
    w = make_windows(prep.features, prep.test_t0[:37], cfg.model.history_steps, cfg.model.horizon_steps)
    torch.manual_seed(4)
    m64 = M.as_float64(build_model(kind, ModelConfig()))
    with torch.no_grad():
        for p in m64.parameters():
            p.add_(0.3 * torch.randn_like(p))
    rng = np.random.default_rng(0)
    us = [w.fut_u, np.zeros_like(w.fut_u), -rng.random(w.fut_u.shape), M.random_hvac_sequences(w, rng)]
    each = [M.predict_scaled(m64, w.with_u(u)) for u in us]
    with shards.threads(shard_threads):
        many = M.predict_scaled_many(m64, w, us, batch_size=16)
    assert len(many) == len(us)
    for a, b in zip(each, many, strict=True):
        np.testing.assert_array_equal(a, b)
    assert not np.allclose(many[1], many[2])  # the sequences do move the prediction
