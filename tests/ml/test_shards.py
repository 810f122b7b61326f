"""A batch of windows as shards in threads (service.ml.shards): the same gradient and predictions as the
whole batch in one thread, up to the order of the sums, the same result on every repeat, and one shard
(the default) exactly the code without shards."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch

from service.ml import metrics as M
from service.ml import shards
from service.ml.data import make_windows
from service.ml.models import ModelConfig, ModNN
from service.ml.train import _Steps, prepare
from tests.ml.conftest import small_cfg


def test_parts_cover_the_items_in_order() -> None:
    assert shards.parts(10, 2) == [slice(0, 5), slice(5, 10)]
    assert shards.parts(7, 3) == [slice(0, 2), slice(2, 4), slice(4, 7)]
    assert shards.parts(1, 2) == [slice(0, 1)]  # never an empty shard
    assert shards.parts(0, 2) == []
    with pytest.raises(ValueError, match="1..8"):
        with shards.threads(0):
            pass


def test_the_shard_count_is_the_calling_threads_and_workers_take_its_grad_mode() -> None:
    seen: list[tuple[int, bool, str]] = []

    def record(part: slice) -> int:
        seen.append((part.start, torch.is_grad_enabled(), threading.current_thread().name))
        return part.start

    with shards.threads(2):
        other: list[int] = []
        t = threading.Thread(target=lambda: other.append(shards.count()))
        t.start()
        t.join()
        assert other == [1]  # another thread (a decision's) does not split
        with torch.no_grad():
            assert shards.map_parts(record, 8) == [0, 4]
    assert shards.count() == 1
    assert sorted((s, g) for s, g, _ in seen) == [(0, False), (4, False)]
    assert any(name.startswith("modnn-shard") for _, _, name in seen)


def test_a_failing_shard_raises_in_the_caller() -> None:
    def fail_late(part: slice) -> int:
        if part.start:
            raise RuntimeError("shard 2")
        return 0

    with shards.threads(2), pytest.raises(RuntimeError, match="shard 2"):
        shards.map_parts(fail_late, 4)


@pytest.fixture(scope="module")
def batch(rc_frame):
    cfg = small_cfg()
    prep = prepare(rc_frame, cfg)
    mc = cfg.model
    return cfg, make_windows(prep.features, prep.train_t0[:40], mc.history_steps, mc.horizon_steps)


def _grads(model: ModNN, cfg, w, n: int) -> tuple[float, list[torch.Tensor]]:
    tr = M._tensors(w, torch.float32)
    y = torch.as_tensor(w.target, dtype=torch.float32)
    model.zero_grad(set_to_none=True)
    with shards.threads(n):
        loss = _Steps(model, tr, y, cfg).backward(torch.arange(len(y)))
    return loss, [p.grad.clone() for p in model.parameters()]


def test_two_shards_give_the_batch_gradient_and_the_same_on_every_repeat(batch) -> None:
    cfg, w = batch
    torch.manual_seed(0)
    model = ModNN(ModelConfig())
    loss1, g1 = _grads(model, cfg, w, 1)
    loss2, g2 = _grads(model, cfg, w, 2)
    assert loss2 == pytest.approx(loss1, rel=1e-5)
    for a, b in zip(g1, g2, strict=True):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-6 * float(a.abs().max()))
    for _ in range(3):  # whichever shard finishes first
        loss, g = _grads(model, cfg, w, 2)
        assert loss == loss2 and all(torch.equal(a, b) for a, b in zip(g, g2, strict=True))


def test_one_shard_is_the_plain_batch_loss(batch) -> None:
    cfg, w = batch
    torch.manual_seed(1)
    model = ModNN(ModelConfig())
    tr, y = M._tensors(w, torch.float32), torch.as_tensor(w.target, dtype=torch.float32)
    err2 = (model(**tr) - y) ** 2
    plain = err2.mean() + cfg.short_horizon_weight * err2[:, : cfg.short_horizon_steps].mean()
    plain.backward()
    expected = [p.grad.clone() for p in model.parameters()]
    loss, got = _grads(model, cfg, w, 1)
    assert loss == float(plain.detach())
    assert all(torch.equal(a, b) for a, b in zip(expected, got, strict=True))


def test_predictions_in_shards_are_the_whole_batchs(batch) -> None:
    _, w = batch
    torch.manual_seed(2)
    m64 = M.as_float64(ModNN(ModelConfig()))
    whole = M.predict_scaled(m64, w)
    with shards.threads(2):
        split = M.predict_scaled(m64, w, batch_size=16)  # batches of 16, each in two shards
    np.testing.assert_allclose(split, whole, rtol=0, atol=1e-12)
