"""Fixtures for the registry/training tests: tiny training settings and readings of a fake or real building.

Training in these tests is deliberately tiny (2-3 epochs, small hidden sizes, strided windows):
the point is the registry's behaviour, not the model's accuracy. The one end-to-end test on the
EnergyPlus testbed (test_e2e.py) trains with the real defaults.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from datetime import datetime
from types import SimpleNamespace
from typing import Any

import pytest
from sqlalchemy.orm import Session

from service.config import Settings
from service.domain import buildings, readings
from service.storage.models import Building

# Fast enough for a test (seconds per kind on the RC fake), slow enough to produce real checkpoints.
TINY_TRAINING: dict[str, Any] = {
    "training_max_epochs": 2,
    "training_max_seconds": 20.0,
    "training_config": {
        "train_stride": 4,
        "val_stride": 8,
        "test_stride": 4,
        "model": {"hidden_size": 8, "latent_size": 4, "lstm_hidden_size": 8},
    },
    "policy_max_epochs": 2,
    "policy_max_seconds": 10.0,
    "policy_config": {"hidden_size": 16, "n_augment": 0, "stride": 4},
    "worker_poll_s": 0.1,
    "lease_s": 3.0,
}


@pytest.fixture
def tiny_settings(settings_factory: Callable[..., Settings]) -> Callable[..., Settings]:
    """Build settings with tiny training (overrides on top)."""

    def make(**overrides: Any) -> Settings:
        return settings_factory(**{**TINY_TRAINING, **overrides})

    return make


@pytest.fixture(scope="session")
def rc_records() -> list[dict[str, Any]]:
    """Ten days of the RC fake building (June 2017, UTC-7) as reading records (timestamp ISO text)."""
    from tests.ml.rc_fake import simulate

    return simulate(days=10, seed=3).records()


def as_readings(records: Sequence[dict[str, Any]]) -> list[SimpleNamespace]:
    """Turn records (ISO timestamps) into objects that readings.ingest accepts."""
    return [SimpleNamespace(**{**r, "timestamp": datetime.fromisoformat(r["timestamp"])}) for r in records]


def new_building(session: Session, name: str = "fake house", timezone: str = "Etc/GMT+7") -> Building:
    """Create a building directly in the domain."""
    building, _token = buildings.create(session, name=name, timezone=timezone)
    return building


def ingest(session: Session, building_id: str, records: Sequence[dict[str, Any]]) -> None:
    """Store readings through the domain (no trigger check)."""
    readings.ingest(session, building_id=building_id, readings=as_readings(records),
                    now=datetime.fromisoformat("2030-01-01T00:00:00+00:00"))
