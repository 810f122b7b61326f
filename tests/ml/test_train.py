"""Trainer, metrics dict, checkpoint round trip and validation, predict, registry."""

from __future__ import annotations

import dataclasses
import io

import numpy as np
import pytest
import torch

from service.ml import metrics as M
from service.ml.data import DataError, make_windows
from service.ml.models import ModelConfig, build_model
from service.ml.train import (
    CheckpointError,
    TrainConfig,
    load_checkpoint,
    prepare,
    recent_weights,
    train_and_evaluate,
)
from tests.ml.conftest import small_cfg
from tests.ml.rc_fake import simulate

METRIC_KEYS = {"mae_c", "rmse_c", "mape_pct", "trv_plus_ch", "trv_minus_ch", "mmd"}


def test_metrics_and_history(trained_modnn, trained_lstm):
    for tm in (trained_modnn, trained_lstm):
        assert METRIC_KEYS <= tm.metrics.keys()
        assert all(np.isfinite(tm.metrics[k]) for k in METRIC_KEYS)
        assert 0 < len(tm.history) <= 4
        assert {"epoch", "train_loss", "val_loss", "seconds"} <= tm.history[0].keys()
        dw = tm.data_window
        assert dw["start"] < dw["train"][1] < dw["validation"][0] < dw["test"][0] <= dw["end"]
    assert trained_modnn.metrics["trv_plus_ch"] == 0.0 and trained_modnn.metrics["trv_minus_ch"] == 0.0


def test_progress_and_loss_decreases(rc_frame):
    seen = []
    tm = train_and_evaluate(rc_frame, "modnn", small_cfg(max_epochs=6, patience=50),
                            progress=lambda e, tr, va: seen.append((e, tr, va)))
    assert [e for e, _, _ in seen] == list(range(1, 7))
    assert seen[-1][1] < seen[0][1]
    assert tm.metrics["mae_c"] < 3.0


def test_early_stopping_restores_best(rc_frame):
    tm = train_and_evaluate(rc_frame, "lstm", small_cfg(max_epochs=30, patience=1, learning_rate=3e-2))
    vals = [h["val_loss"] for h in tm.history]
    assert len(vals) < 30  # stopped early
    best = min(vals)
    # The restored weights are the best epoch's: re-computing the validation loss gives it back.
    prep = prepare(rc_frame, tm.config)
    mc = tm.model_config
    w = make_windows(prep.features, prep.val_t0, mc.history_steps, mc.horizon_steps)
    with torch.no_grad():
        pred = tm.model(**M._tensors(w, torch.float32)).double().numpy()
    assert np.mean((pred - w.target) ** 2) * tm.scalers.temp_scale_c**2 == pytest.approx(best, rel=1e-3)


def test_wall_time_budget(rc_frame):
    tm = train_and_evaluate(rc_frame, "modnn", small_cfg(max_epochs=50, patience=50, max_train_seconds=0.0))
    assert len(tm.history) == 1


def test_checkpoint_roundtrip(trained_modnn, rc_frame):
    tm = trained_modnn
    back = load_checkpoint(tm.to_bytes())
    assert back.kind == "modnn" and back.config == tm.config and back.scalers == tm.scalers
    assert back.metrics == tm.metrics and back.data_window == tm.data_window and back.history == tm.history
    w = tm.windows(rc_frame, np.array([100, 300]))
    np.testing.assert_array_equal(back.predict_windows(w), tm.predict_windows(w))


def test_checkpoint_rejects_corrupt_and_nonfinite(trained_lstm):
    data = trained_lstm.to_bytes()
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        load_checkpoint(data[: len(data) // 2])
    with pytest.raises(CheckpointError):
        load_checkpoint(b"garbage")
    ck = torch.load(io.BytesIO(data), weights_only=True)
    name = next(iter(ck["state_dict"]))
    ck["state_dict"][name] = ck["state_dict"][name].clone().fill_(float("nan"))
    buf = io.BytesIO()
    torch.save(ck, buf)
    with pytest.raises(CheckpointError, match="not finite"):
        load_checkpoint(buf.getvalue())
    ck["state_dict"][name].fill_(0.0)
    ck["kind"] = "gpt"
    buf = io.BytesIO()
    torch.save(ck, buf)
    with pytest.raises(CheckpointError, match="valid kinds: lstm, modnn"):
        load_checkpoint(buf.getvalue())


def test_predict_from_history_and_forecast(trained_modnn, rc_frame):
    tm = trained_modnn
    t0 = 400
    hist = rc_frame.slice(0, t0 + 1)
    fut = slice(t0 + 1, t0 + 97)
    kw = dict(outdoor_temp_c=rc_frame.outdoor_temp_c[fut], solar_w_m2=rc_frame.solar_w_m2[fut],
              occupancy=rc_frame.occupancy[fut])
    p = tm.predict(hist, hvac_power_w=rc_frame.hvac_power_w[fut], **kw)
    np.testing.assert_allclose(p, tm.predict_windows(tm.windows(rc_frame, np.array([t0])))[0], atol=1e-9)
    two = tm.predict(hist, hvac_power_w=np.stack([np.zeros(96), np.full(96, -2000.0)]), **kw)
    assert two.shape == (2, 96) and (two[1] < two[0]).all()  # more cooling, colder: every step
    with pytest.raises(DataError, match="forecast"):
        tm.predict(hist, hvac_power_w=np.zeros(96), **dict(kw, occupancy=np.zeros(5)))


def test_unknown_kind_lists_valid_names(rc_frame):
    with pytest.raises(ValueError, match="valid kinds: lstm, modnn"):
        build_model("transformer", ModelConfig())
    with pytest.raises(ValueError, match="valid kinds"):
        train_and_evaluate(rc_frame, "transformer", TrainConfig())


def test_too_little_data():
    with pytest.raises(DataError, match="no complete"):
        train_and_evaluate(simulate(days=3, seed=0), "modnn", small_cfg())


def test_warm_start_fine_tunes_the_champion_on_more_days(trained_modnn, trained_lstm):
    # The champion's weights and scalers, at most fine_tune_epochs, and never worse on the new validation
    # days than the champion itself was before the first epoch.
    more = simulate(days=12, seed=3)
    cfg = small_cfg(warm_start=True, fine_tune_steps=None, fine_tune_epochs=2)  # the budget in epochs
    warm = train_and_evaluate(more, "modnn", cfg, init=trained_modnn)
    assert warm.metrics["warm_start"] == 1.0 and len(warm.history) <= 2
    assert warm.scalers == trained_modnn.scalers and "prior_hvac_gain_c_per_kw" not in warm.metrics
    assert warm.metrics["trv_plus_ch"] == 0.0 and warm.metrics["trv_minus_ch"] == 0.0
    # Another kind, another architecture or warm_start off: a fresh model.
    assert train_and_evaluate(more, "modnn", cfg, init=trained_lstm).metrics["warm_start"] == 0.0
    other = small_cfg(model=ModelConfig(hidden_size=8), max_epochs=1, warm_start=True)
    assert train_and_evaluate(more, "modnn", other, init=trained_modnn).metrics["warm_start"] == 0.0
    off = small_cfg(warm_start=False, max_epochs=1)
    assert train_and_evaluate(more, "modnn", off, init=trained_modnn).metrics["warm_start"] == 0.0


def _count_steps(monkeypatch) -> list[int]:
    """Count optimiser steps (one gradient clip per step) of service.ml.train."""
    calls = [0]
    clip = torch.nn.utils.clip_grad_norm_

    def counting(*a, **kw):
        calls[0] += 1
        return clip(*a, **kw)

    monkeypatch.setattr(torch.nn.utils, "clip_grad_norm_", counting)
    return calls


@pytest.mark.parametrize("days", [10, 16])
def test_fine_tune_stops_at_its_step_budget_whatever_the_days(trained_modnn, monkeypatch, days):
    # 10 and 16 days hold about 2 and 4 batches of training windows a pass: the same 7 gradient updates,
    # validation every 3 steps (3 history entries), never more steps however many windows there are.
    frame = simulate(days=days, seed=3)
    calls = _count_steps(monkeypatch)
    cfg = small_cfg(warm_start=True, fine_tune_steps=7, fine_tune_eval_steps=3, patience=100)
    warm = train_and_evaluate(frame, "modnn", cfg, init=trained_modnn)
    assert calls[0] == 7 and warm.metrics["steps"] == 7.0 and warm.metrics["warm_start"] == 1.0
    assert [h["steps"] for h in warm.history] == [3, 6, 7] and warm.metrics["epochs"] == 3.0
    assert warm.metrics["trv_plus_ch"] == 0.0 and warm.metrics["trv_minus_ch"] == 0.0
    # The same budget with the batches weighted toward the newest training days.
    calls[0] = 0
    recent = train_and_evaluate(frame, "modnn", dataclasses.replace(cfg, fine_tune_recent_share=0.5),
                                init=trained_modnn)
    assert calls[0] == 7 and recent.metrics["steps"] == 7.0


def test_fresh_fit_ignores_the_step_budget(rc_frame, monkeypatch):
    # A first model (no champion) trains by epochs: every epoch one pass over the training windows.
    calls = _count_steps(monkeypatch)
    cfg = small_cfg(max_epochs=2, patience=100, fine_tune_steps=1)
    tm = train_and_evaluate(rc_frame, "modnn", cfg)
    n_batches = -(-tm.data_window["n_windows"]["train"] // cfg.batch_size)
    assert len(tm.history) == 2 and calls[0] == 2 * n_batches == tm.metrics["steps"]


def test_recent_weights_put_the_share_on_the_newest_days(rc_frame):
    prep = prepare(rc_frame, small_cfg())
    t0, end = prep.train_t0, prep.split.val_start
    w = recent_weights(t0, rc_frame, end, days=2, share=0.5)
    day = rc_frame.local_day()
    recent = day[t0] >= day[end - 1] - 1
    assert 0 < recent.sum() < len(t0)
    assert w.sum() == pytest.approx(1.0) and w[recent].sum() == pytest.approx(0.5)
    assert recent_weights(t0, rc_frame, end, days=2, share=0.0) is None
    assert recent_weights(t0, rc_frame, end, days=100, share=0.5) is None  # every window is recent: uniform
