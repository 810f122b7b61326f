"""Fixtures for the ML tests: the RC fake building and small trained models (session-scoped, seconds)."""

from __future__ import annotations

import pytest
import torch

from service.ml.models import ModelConfig
from service.ml.train import TrainConfig, train_and_evaluate
from tests.ml.rc_fake import simulate

torch.set_num_threads(1)  # shared 2-core machine: one thread is faster than two under contention


@pytest.fixture(scope="session")
def rc_frame():
    """Ten summer days of the RC fake under the on-off baseline."""
    return simulate(days=10, seed=3)


def small_cfg(**kw) -> TrainConfig:
    """Default architecture (48-step history, 96-step horizon), few epochs."""
    base = dict(model=ModelConfig(), max_epochs=4, max_train_seconds=20.0, train_stride=4, val_stride=8,
                test_stride=4)
    base.update(kw)
    return TrainConfig(**base)


@pytest.fixture(scope="session")
def trained_modnn(rc_frame):
    return train_and_evaluate(rc_frame, "modnn", small_cfg())


@pytest.fixture(scope="session")
def trained_lstm(rc_frame):
    return train_and_evaluate(rc_frame, "lstm", small_cfg())
