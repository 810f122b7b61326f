"""service.ml.layout is what the features, the model, the control law and the fast path agree on.

The numerical comparisons of the two implementations on random weights are in tests/ml/test_serving.py
(test_fast_model_equals_forward_for_random_weights, test_the_fused_plan_for_random_weights_and_every_envelope);
these tests pin each named position to the code that fills or reads it.
"""

from __future__ import annotations

import numpy as np
import torch

from service.ml import layout as L
from service.ml.data import Scalers, build_features, make_windows, window_starts
from service.ml.models import ModelConfig, ModNN
from service.ml.policy import PolicyConfig, policy_inputs
from service.ml.serving import FastModNN, _split_halves
from tests.ml.rc_fake import simulate


def test_the_features_are_in_the_layouts_order():
    frame = simulate(days=1, seed=0)
    sc = Scalers()
    feat = build_features(frame, sc)
    assert feat.ext.shape[1] == L.N_EXT and feat.int_.shape[1] == L.N_INT
    angle = 2 * np.pi * frame.local_hour() / 24
    assert np.array_equal(feat.ext[:, L.EXT_OUTDOOR], sc.t(frame.outdoor_temp_c))
    assert np.array_equal(feat.ext[:, L.EXT_SOLAR], frame.solar_w_m2 / sc.solar_scale_w_m2)
    assert np.allclose(feat.ext[:, L.EXT_SIN], np.sin(angle)) and np.allclose(feat.ext[:, L.EXT_COS], np.cos(angle))
    assert np.array_equal(feat.int_[:, L.INT_OCCUPANCY], frame.occupancy)
    assert L.INT_FEATURES[1:] == L.EXT_FEATURES[L.EXT_SIN:]  # both modules see the same time features


def test_the_merged_columns_are_each_modules_own_inputs():
    enc = L.MERGED_ENCODER_INPUTS
    assert tuple(enc[c] for c in L.ENC_EXT_COLS) == (*L.EXT_FEATURES, *L.ENCODER_EXTRAS)
    assert tuple(enc[c] for c in L.ENC_INT_COLS) == (*L.INT_FEATURES, *L.ENCODER_EXTRAS)
    dec = L.MERGED_DECODER_INPUTS
    assert tuple(dec[c] for c in L.DEC_EXT_COLS) == L.EXT_FEATURES
    assert tuple(dec[c] for c in L.DEC_INT_COLS) == L.INT_FEATURES
    model = ModNN(ModelConfig())
    assert model.enc_ext.input_size == len(L.ENC_EXT_COLS) and model.enc_int.input_size == len(L.ENC_INT_COLS)
    assert model.dec_ext.input_size == len(L.DEC_EXT_COLS) and model.dec_int.input_size == len(L.DEC_INT_COLS)
    fast = FastModNN(model, 96, compiled=False)
    assert fast.enc_np.w_ih_t.shape[0] == len(enc) and fast.dec_np.w_ih_t.shape[0] == len(dec)
    # The merged hidden state is [external, internal], gates r, z, n: the halves are the modules' GRUs.
    w_ih, _, _ = _split_halves(fast.dec_np)
    h = model.cfg.hidden_size
    for p, gru in enumerate((model.dec_ext, model.dec_int)):
        cols = L.DEC_EXT_COLS if p == 0 else L.DEC_INT_COLS
        scale = np.concatenate([np.full(2 * h, 0.5), np.ones(h)])  # NumpyGRU halves r and z
        want = gru.weight_ih_l0.detach().double().numpy().T * scale
        assert np.allclose(w_ih[p][list(cols)], want)
    assert L.MERGED_HALVES == ("external", "internal") and L.GRU_GATES == ("r", "z", "n")


def test_the_envelope_rates_are_in_the_layouts_order():
    cfg = ModelConfig(envelope_nodes=2)
    model = ModNN(cfg)
    assert tuple(model.init_envelope_rates()) == L.ENVELOPE_RATES
    with torch.no_grad():
        model.envelope_raw.copy_(torch.tensor([0.1, 0.2, 0.3, 0.4]))
        a, a_out, a_mo = model.envelope()
    bound = {"a_out": cfg.max_envelope_rate, "a_am": cfg.max_mass_rate, "a_ma": cfg.max_envelope_rate,
             "a_mo": cfg.max_envelope_rate}
    rate = {n: bound[n] * torch.sigmoid(torch.tensor(0.1 * (i + 1))) for i, n in enumerate(L.ENVELOPE_RATES)}
    air, mass = L.ENVELOPE_STATES.index("air"), L.ENVELOPE_STATES.index("mass")
    assert torch.allclose(a_out, rate["a_out"]) and torch.allclose(a_mo, rate["a_mo"])
    assert torch.allclose(a[air, mass], rate["a_am"]) and torch.allclose(a[mass, air], rate["a_ma"])
    assert torch.allclose(a[air, air], 1 - rate["a_out"] - rate["a_am"])
    with torch.no_grad():
        fresh = ModNN(cfg).envelope()[0]
    assert torch.allclose(fresh[air, mass], torch.tensor(L.INIT_ENVELOPE_RATES[1]))


def test_the_policy_inputs_are_the_layouts_blocks():
    frame = simulate(days=3, seed=1)
    sc = Scalers()
    h, f = 48, 96
    w = make_windows(build_features(frame, sc), window_starts(frame, h, f)[:3], h, f)
    rng = np.random.default_rng(0)
    upper, price = rng.choice([24.0, 32.0], (3, f)), rng.choice([1.0, 3.0], (3, f))
    cfg = PolicyConfig()
    x = policy_inputs(w, upper, price, cfg, sc.temp_center_c, sc.temp_scale_c)
    assert x.shape == (3, L.policy_input_size(h, f))
    blocks = {
        "hist_temp": w.hist_temp, "hist_u": w.hist_u, "outdoor_temp": w.fut_ext[..., L.EXT_OUTDOOR],
        "solar": w.fut_ext[..., L.EXT_SOLAR], "occupancy": w.fut_int[..., L.INT_OCCUPANCY],
        "upper_c": (upper - sc.temp_center_c) / sc.temp_scale_c, "price": price / cfg.peak_price,
        "hour_sin": w.hist_ext[:, -1, L.EXT_SIN : L.EXT_SIN + 1], "hour_cos": w.hist_ext[:, -1, L.EXT_COS : L.EXT_COS + 1],
    }
    assert [n for n, _ in L.POLICY_INPUT_BLOCKS] == list(blocks)
    assert np.array_equal(x, np.concatenate([blocks[n] for n, _ in L.POLICY_INPUT_BLOCKS], axis=1))
