"""ModNN's linear prior (service.ml.train.arx_prior) and the MMD estimator's noise at a short test split."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from service.ml import metrics as M
from service.ml.gate import GateThresholds
from service.ml.models import ModelConfig, build_model
from service.ml.train import TrainConfig, _apply_prior, arx_prior, prepare
from tests.ml.rc_fake import simulate


def true_one_step_response(seed: int, k: int, du_w: float = -1000.0) -> tuple[float, float]:
    """(dT_k/du_k degC/kW, share given back at k+1) of the RC fake, by an open-loop impulse at step k."""
    fr = simulate(days=10, seed=seed)
    u = fr.hvac_power_w.copy()
    a = simulate(days=10, seed=seed, hvac_power_w=u, noise_c=0.0)
    u[k] += du_w
    b = simulate(days=10, seed=seed, hvac_power_w=u, noise_c=0.0)
    d0 = (b.zone_temp_c[k] - a.zone_temp_c[k]) / du_w * 1000.0
    d1 = (b.zone_temp_c[k + 1] - a.zone_temp_c[k + 1]) / du_w * 1000.0
    return d0, 1.0 - d1 / d0


def test_arx_prior_recovers_the_one_step_hvac_gain_from_closed_loop_data(rc_frame):
    prep = prepare(rc_frame, TrainConfig())
    prior = arx_prior(rc_frame, prep)
    assert prior is not None
    sc = prep.scalers
    gain = prior["hvac_gain"] * sc.temp_scale_c / sc.u_scale_w * 1000.0
    true_gain, true_giveback = true_one_step_response(seed=3, k=300)
    # Measured: ARX 0.291 vs impulse 0.281 degC/kW, give-back 0.143 vs 0.128 (on-off closed-loop data).
    assert gain == pytest.approx(true_gain, rel=0.1)
    assert prior["giveback"] == pytest.approx(true_giveback, abs=0.05)


def test_prior_sets_the_initial_gain_and_keeps_the_sign_structure(rc_frame):
    prep = prepare(rc_frame, TrainConfig())
    prior = arx_prior(rc_frame, prep)
    torch.manual_seed(0)
    model = build_model("modnn", ModelConfig())
    _apply_prior(model, prior)
    g = float((model.hvac_w() * model.balance_b()).sum().detach())
    assert g == pytest.approx(prior["hvac_gain"], rel=1e-4)
    a, a_out, _ = (t.detach() for t in model.envelope())
    assert float(a_out + a[0, 1]) == pytest.approx(prior["giveback"], rel=1e-3)  # 1 - A_00 = give-back
    assert (a >= 0).all() and (torch.diagonal(a) > 0).all()
    # A huge give-back is clipped inside the rate bound, never past it.
    model.init_linear_prior(0.1, air_mass_rate=5.0)
    assert float(model.envelope()[0][0, 1].detach()) < model.cfg.max_mass_rate


def test_no_prior_without_hvac_activity():
    fr = simulate(days=6, seed=1, hvac_power_w=np.zeros(6 * 96))
    prep = prepare(fr, TrainConfig())
    assert arx_prior(fr, prep) is None  # c_u not identifiable: ModelConfig's defaults stay


def test_mmd_noise_floor_at_a_short_test_split_is_below_the_gate():
    """Two samples of the same (du, dT) distribution, sized like the 14-day split (P 2000, Q ~290 pairs).

    Measured over 40 draws of the RC fake's pairs: mean 0.019, 95th percentile 0.060, max 0.069; an
    estimate of a perfect model is therefore not at the gate's 0.12 by sampling noise alone.
    """
    fr = simulate(days=30, seed=5)
    q = M.measured_pairs(fr.zone_temp_c, fr.hvac_power_w, fr.segments())
    vals = []
    for s in range(20):
        rng = np.random.default_rng(s)
        i = rng.permutation(len(q))
        vals.append(M.standardised_mmd(q[i[:2000]], q[i[2000:2290]], rng)[0])
    assert max(vals) < 0.09 < GateThresholds().mmd_max
    assert np.mean(vals) < 0.04
