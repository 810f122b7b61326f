"""ModNN's whole-horizon guarantee: dT_{t+k}/du_{t+j} > 0 for j <= k, = 0 for j > k, and TRV = 0 exactly.

Random weights (scaled up so the GRUs saturate), random inputs, and inputs
found by gradient ascent on -min(causal Jacobian entry). The same search on
an unconstrained LSTM finds negative entries, so the harness can fail.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from service.ml import metrics as M
from service.ml.data import Scalers, build_features, make_windows, window_starts
from service.ml.models import ModelConfig, ModNN, Seq2SeqLSTM

H, F = 48, 96


def random_inputs(gen, b=1, scale=1.0):
    def r(*shape):
        return torch.randn(*shape, generator=gen, dtype=torch.float64) * scale

    return dict(hist_ext=r(b, H, 4), hist_int=r(b, H, 3), hist_temp=r(b, H), hist_u=r(b, H),
                fut_ext=r(b, F, 4), fut_int=r(b, F, 3), fut_u=r(b, F))


def randomise(model, gen, scale):
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=gen, dtype=p.dtype) * scale)
    return model


def jac(model, x):
    """(F, F) Jacobian of the predicted temps wrt the future u for one window (create_graph for ascent)."""
    rest = {k: v for k, v in x.items() if k != "fut_u"}
    return torch.autograd.functional.jacobian(lambda u: model(**rest, fut_u=u[None])[0], x["fut_u"][0],
                                              create_graph=True, vectorize=True)


def adversarial_min_entry(model, x, steps=15, lr=0.1):
    """Gradient ascent on -min causal Jacobian entry over all inputs; returns the smallest entry seen."""
    x = {k: v.clone().requires_grad_(True) for k, v in x.items()}
    opt = torch.optim.Adam(x.values(), lr=lr)
    lower = torch.tril(torch.ones(F, F, dtype=torch.bool))
    worst = np.inf
    for _ in range(steps):
        j = jac(model, x)
        m = j[lower].min()
        worst = min(worst, float(m.detach()))
        opt.zero_grad()
        m.backward()  # minimise the smallest entry = ascent on its negative
        opt.step()
    return worst, jac(model, x).detach()


@pytest.mark.parametrize("seed, wscale, nodes", [(0, 0.3, 2), (1, 1.0, 2), (2, 3.0, 2), (3, 1.0, 1), (4, 2.0, 0)])
def test_modnn_jacobian_sign_random_and_adversarial(seed, wscale, nodes):
    gen = torch.Generator().manual_seed(seed)
    model = randomise(ModNN(ModelConfig(envelope_nodes=nodes)).double(), gen, wscale)
    lower = torch.tril(torch.ones(F, F, dtype=torch.bool))
    for _ in range(3):
        j = jac(model, random_inputs(gen, scale=3.0)).detach()
        assert (j[lower] > 0).all(), f"causal entry <= 0: min {float(j[lower].min())}"
        assert (j[~lower] == 0).all(), "non-causal entry (j > k) is not exactly 0"
    worst, j = adversarial_min_entry(model, random_inputs(gen))
    assert worst > 0 and (j[lower] > 0).all() and (j[~lower] == 0).all()


def test_harness_finds_lstm_violations():
    gen = torch.Generator().manual_seed(0)
    model = randomise(Seq2SeqLSTM(ModelConfig()).double(), gen, 0.5)
    worst, _ = adversarial_min_entry(model, random_inputs(gen), steps=5)
    assert worst < 0, "an unconstrained LSTM should have a negative dT/du entry somewhere"


def test_metrics_jacobian_units_and_shape(trained_modnn, rc_frame):
    tm = trained_modnn
    t0 = window_starts(rc_frame, H, F)[-1:]
    w = make_windows(build_features(rc_frame, tm.scalers), t0, H, F)
    j = M.jacobian_dT_du(tm.model, w, tm.scalers)
    assert j.shape == (F, F)
    assert (np.tril(j) + np.triu(np.ones((F, F)), 1) > 0).all() and (np.triu(j, 1) == 0).all()


def _trv_on(model, frame, stride=8):
    sc = Scalers.fit(frame)
    w = make_windows(build_features(frame, sc), window_starts(frame, H, F, stride=stride), H, F)
    return M.trv(M.as_float64(model), w, sc)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_trv_exactly_zero_fresh_modnn(rc_frame, seed):
    torch.manual_seed(seed)
    r = _trv_on(ModNN(ModelConfig()), rc_frame)
    assert r["trv_plus_ch"] == 0.0 and r["trv_minus_ch"] == 0.0


def test_trv_exactly_zero_trained_modnn(trained_modnn, rc_frame):
    assert trained_modnn.metrics["trv_plus_ch"] == 0.0
    assert trained_modnn.metrics["trv_minus_ch"] == 0.0
    r = _trv_on(trained_modnn.model, rc_frame, stride=1)  # every window of the whole frame
    assert r["trv_plus_ch"] == 0.0 and r["trv_minus_ch"] == 0.0
