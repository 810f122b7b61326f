"""The checks beyond the recorded data (service.ml.probes): the dT/du search and TRV under probe sequences.

ModNN (random weights, bounds far beyond the data) never shows a negative entry or a probe
violation; an unconstrained LSTM and a hand-built model that is consistent wherever the data
has samples and inverted in between, or beyond the recorded cooling within the actuator's, are
caught, while TRV on the recorded windows passes them.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from torch import nn

from service.ml import metrics as M
from service.ml import probes as P
from service.ml.data import Scalers, build_features, make_windows, window_starts
from service.ml.gate import GateThresholds, evaluate_gate
from service.ml.models import ModelConfig, ModNN, Seq2SeqLSTM
from service.ml.train import evaluate, prepare
from tests.ml.conftest import small_cfg

H, F = 48, 96


@pytest.fixture(scope="module")
def rc_windows(rc_frame):
    """Windows of the whole RC frame (every 8th decision point), its scalers and the data's bounds."""
    sc = Scalers.fit(rc_frame)
    feat = build_features(rc_frame, sc)
    w = make_windows(feat, window_starts(rc_frame, H, F, stride=8), H, F)
    return w, sc, P.ProbeBounds.fit(feat, slice(None), sc)


def randomise(model: nn.Module, seed: int, scale: float) -> nn.Module:
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=gen, dtype=p.dtype) * scale)
    return model


def wide(bounds: P.ProbeBounds) -> P.ProbeBounds:
    """Bounds far beyond the data and the actuator: u in [-5, 5] scaled, disturbances +-5 scaled units."""
    return P.ProbeBounds(u_lo=-5.0, u_hi=5.0, ext_lo=bounds.ext_lo - 5, ext_hi=bounds.ext_hi + 5,
                         occ_lo=-5.0, occ_hi=5.0)


@pytest.mark.parametrize("seed, wscale, nodes, far", [(0, 0.3, 2, False), (1, 3.0, 2, True), (2, 1.0, 0, True)])
def test_modnn_search_finds_no_negative_entry(rc_windows, seed, wscale, nodes, far):
    w, sc, bounds = rc_windows
    b = wide(bounds) if far else bounds
    model = randomise(ModNN(ModelConfig(envelope_nodes=nodes)), seed, wscale)
    r = P.jacobian_search(model, w, b, sc, seed)
    assert r["jacobian_min"] > 0, r  # (A^(k-j))_00 b.W_h, at the search's worst inputs
    p = P.trv_probe(M.as_float64(model), w, b, sc, seed)
    assert p["trv_probe_ch"] == 0.0, p


def test_search_finds_lstm_violations(rc_windows):
    w, sc, bounds = rc_windows
    model = randomise(Seq2SeqLSTM(ModelConfig()), 0, 0.5)
    start = P.jacobian_search(model, w, bounds, sc, 0, steps=0)
    found = P.jacobian_search(model, w, bounds, sc, 0)
    assert found["jacobian_min"] < 0 and found["jacobian_min"] <= start["jacobian_min"]
    assert P.trv_probe(M.as_float64(model), w, bounds, sc, 0)["trv_probe_ch"] > 0


def test_checks_are_seeded(rc_windows):
    w, sc, bounds = rc_windows
    model = randomise(Seq2SeqLSTM(ModelConfig()), 1, 0.5)
    m64 = M.as_float64(model)
    a = {**P.jacobian_search(model, w, bounds, sc, 3), **P.trv_probe(m64, w, bounds, sc, 3)}
    b = {**P.jacobian_search(model, w, bounds, sc, 3), **P.trv_probe(m64, w, bounds, sc, 3)}
    assert a == b


def test_probe_sequences_stay_in_bounds_and_are_new(rc_windows):
    w, _, bounds = rc_windows
    u = P.probe_sequences(w, bounds, np.random.default_rng(0))
    assert u.shape == (3 * len(w), F)
    assert u.min() >= bounds.u_lo and u.max() <= bounds.u_hi
    onoff, step = u[: len(w)], u[len(w) : 2 * len(w)]
    assert (np.count_nonzero(np.diff(step, axis=1), axis=1) <= 1).all()  # one switch at most
    assert (np.count_nonzero(np.diff(onoff, axis=1), axis=1) <= 8).all()
    levels = -onoff.min(axis=1) / -bounds.u_lo
    assert ((levels == 0) | ((levels >= 0.3) & (levels <= 1))).all() and np.ptp(levels[levels > 0]) > 0.3


class InvertedBetween(nn.Module):
    """A hand-built model with the models' interface: T_k = T0 + sum_j (0.01 (Tout_j - T0) + 0.05 phi(u_j)),
    phi(u) = u where the data has samples (off, or cooling of at least ``gap``, scaled) and
    phi(u) = -gap - u in between, where more cooling warms the zone."""

    def __init__(self, gap: float):
        super().__init__()
        self.gap = gap

    def forward(self, hist_ext, hist_int, hist_temp, hist_u, fut_ext, fut_int, fut_u):
        inside = (fut_u > -self.gap) & (fut_u < 0)
        phi = torch.where(inside, -self.gap - fut_u, fut_u)
        t0 = hist_temp[:, -1:]
        return t0 + torch.cumsum(0.01 * (fut_ext[..., 0] - t0) + 0.05 * phi, dim=1)


def test_model_wrong_only_between_the_recorded_values_is_rejected(rc_frame):
    cfg = small_cfg()
    prep = prepare(rc_frame, cfg)
    u = prep.features.u
    gap = 0.99 * float(-u[u < 0].max())  # every recorded cooling is stronger than this (on-off data)
    assert 0.3 < gap / -u.min() < 0.9, "the RC fake's on-off controller leaves a gap of unrecorded powers"
    metrics = evaluate(InvertedBetween(gap), rc_frame, prep, cfg)
    # On the recorded windows, with HVAC off and with maximum cooling, it is consistent ...
    assert metrics["trv_plus_ch"] == 0.0 and metrics["trv_minus_ch"] == 0.0
    # ... but not beyond them, and the gate (physics checks alone) rejects it.
    assert metrics["jacobian_min"] < 0 and metrics["trv_probe_ch"] > 0
    report = evaluate_gate(metrics, GateThresholds(mmd_max=10.0, mae_max_c=100.0))
    failed = [c.name for c in report.checks if not c.passed]
    assert not report.passed and failed == ["jacobian_min", "trv_probe_ch"]


class InvertedBeyond(nn.Module):
    """A hand-built model with the models' interface: as :class:`InvertedBetween` without the gap, but
    phi(u) = u only down to ``-limit`` (the recorded range) and -2 limit - u beyond it, where more cooling
    than the data ever saw warms the zone."""

    def __init__(self, limit: float):
        super().__init__()
        self.limit = limit

    def forward(self, hist_ext, hist_int, hist_temp, hist_u, fut_ext, fut_int, fut_u):
        phi = torch.where(fut_u < -self.limit, -2 * self.limit - fut_u, fut_u)
        t0 = hist_temp[:, -1:]
        return t0 + torch.cumsum(0.01 * (fut_ext[..., 0] - t0) + 0.05 * phi, dim=1)


def test_model_wrong_only_beyond_the_recorded_cooling_is_rejected_within_the_actuators_range(rc_frame):
    cfg = small_cfg()
    prep = prepare(rc_frame, cfg)
    recorded_w = prep.scalers.max_cooling_w
    model = InvertedBeyond(prep.scalers.u(recorded_w))
    th = GateThresholds(mmd_max=10.0, mae_max_c=100.0)
    # Bounded by the recorded cooling, nothing is wrong: the checks pass it ...
    within = evaluate(model, rc_frame, prep, cfg)
    assert within["trv_plus_ch"] == within["trv_minus_ch"] == 0.0
    assert within["jacobian_min"] >= 0 and within["trv_probe_ch"] == 0.0 and evaluate_gate(within, th).passed
    # ... up to an actuator that can cool 60 % more than the data recorded, both checks reject it.
    actuator = evaluate(model, rc_frame, prep, dataclasses.replace(cfg, actuator_max_cooling_w=1.6 * recorded_w))
    assert actuator["trv_plus_ch"] == actuator["trv_minus_ch"] == 0.0
    assert actuator["jacobian_min"] < 0 and actuator["trv_probe_ch"] > 0
    failed = [c.name for c in evaluate_gate(actuator, th).checks if not c.passed]
    assert failed == ["jacobian_min", "trv_probe_ch"]
    # An actuator weaker than the data's largest cooling does not narrow the search.
    weaker = evaluate(model, rc_frame, prep, dataclasses.replace(cfg, actuator_max_cooling_w=0.5 * recorded_w))
    assert weaker == {**within, "probe_seconds": weaker["probe_seconds"]}


def test_trained_models_carry_the_checks(trained_modnn, trained_lstm):
    m = trained_modnn.metrics
    assert m["jacobian_min"] > 0 and m["trv_probe_ch"] == 0.0 and m["probe_seconds"] > 0
    checks = {c.name: c for c in evaluate_gate(m).checks}
    assert checks["jacobian_min"].passed and checks["trv_probe_ch"].passed
    assert checks["jacobian_min"].threshold == 0.0 and checks["trv_probe_ch"].threshold == 0.0
    assert np.isfinite(trained_lstm.metrics["jacobian_min"]) and trained_lstm.metrics["trv_probe_ch"] >= 0
