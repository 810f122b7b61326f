"""Training faults the registry tests do not already cover: non-finite weights, corrupt artifacts in the database.

Covered elsewhere (docs/reliability.md, "Training faults"), not repeated here:
tests/registry/test_worker_process.py — a run that raises, a child that crashes or is killed,
one that runs past ``training_timeout_s``; tests/registry/test_execution.py — too little data,
a control law that fails to train; tests/decisions/test_decision_api.py — a champion loader
that raises (with a stand-in loader).

Here the real code paths: a model whose weights go non-finite during training, or after its
evaluation, never becomes champion; a champion whose artifact is corrupted in the database is
detected when the service loads it, and the decision falls back (no 500), and a training run
against such a champion neither crashes nor promotes blindly.
"""

from __future__ import annotations

import io
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest
import torch
from sqlalchemy import Engine, func, select, update
from sqlalchemy.orm import Session

from service.config import Settings
from service.domain import buildings, registry
from service.domain import training_worker as tw
from service.ml import train as ml_train
from service.ml.train import CheckpointError, load_checkpoint
from service.storage.base import utcnow
from service.storage.models import ModelVersion, Reading
from tests.conftest import TestClient
from tests.registry.conftest import TINY_TRAINING, ingest
from tests.registry.test_execution import LOOSE_GATE, run_in_process


@pytest.fixture(scope="session")
def champion_artifacts(rc_records: list[dict[str, Any]]) -> tuple[bytes, bytes]:
    """A tiny ModNN and its control law trained once on the RC fake (model and policy checkpoints)."""
    from service.ml.policy import PolicyConfig, train_policy
    from service.ml.train import TrainConfig, train_and_evaluate
    from tests.ml.rc_fake import simulate

    frame = simulate(days=10, seed=3)
    tm = train_and_evaluate(frame, "modnn", TrainConfig(max_epochs=1, train_stride=8, val_stride=8, test_stride=8))
    tp = train_policy(tm, frame, PolicyConfig(epochs=1, hidden_size=8, n_augment=0, stride=8))
    return tm.to_bytes(), tp.to_bytes()


@pytest.fixture
def champion(session: Session, champion_artifacts: tuple[bytes, bytes], rc_records: list[dict[str, Any]]) -> Iterator[Any]:
    """A building with the RC fake's readings and a champion v1; yields (building, gateway token, snapshot())."""
    b, token = buildings.create(session, name="fault house", timezone="Etc/GMT+7")
    ingest(session, b.id, rc_records)
    now = utcnow()
    session.add(ModelVersion(
        building_id=b.id, version=1, kind="modnn", created_at=now, data_start=now, data_end=now, data_digest="0" * 64,
        config={}, metrics={"mae_c": 0.5}, history=[], gate={"passed": True, "checks": []}, status="champion",
        artifact=champion_artifacts[0], policy_artifact=champion_artifacts[1], promoted_at=now,
    ))
    session.commit()

    def snapshot() -> tuple[Any, ...]:
        session.rollback()
        champ = registry.get_champion(session, building_id=b.id)
        assert champ is not None
        return champ.id, champ.version, champ.artifact, champ.policy_artifact

    yield b, token, snapshot


def nan_weights(model: torch.nn.Module) -> None:
    with torch.no_grad():
        for p in model.parameters():
            p.fill_(float("nan"))


def tiny(settings_factory: Callable[..., Settings]) -> Settings:
    return settings_factory(**TINY_TRAINING, **LOOSE_GATE)


def new_versions(session: Session, building_id: str) -> list[ModelVersion]:
    session.rollback()
    return [mv for mv in registry.get_all(session, building_id=building_id) if mv.version > 1]


@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)  # backend-independent; the run writes on both elsewhere
def test_weights_that_diverge_to_nan_in_training_are_rejected(
    session: Session, engine: Engine, champion: Any, settings_factory: Callable[..., Settings],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    building, _token, snapshot = champion
    before = snapshot()
    real_fit = ml_train.fit

    def diverging_fit(model: torch.nn.Module, *args: Any, **kwargs: Any) -> Any:
        history = real_fit(model, *args, **kwargs)
        nan_weights(model)  # as an exploding gradient leaves them; the evaluation then sees NaN
        return history

    monkeypatch.setattr(ml_train, "fit", diverging_fit)
    run = run_in_process(engine, tiny(settings_factory), building.id, ["modnn"])
    (mv,) = new_versions(session, building.id)
    assert mv.status == "rejected", (run.status, run.error, mv.status)
    failed = {c["name"] for c in mv.gate["checks"] if not c["passed"]}
    assert {"mae_c", "mmd"} <= failed, mv.gate
    assert run.result is not None and run.result["promoted_version"] is None
    assert snapshot() == before
    with pytest.raises(CheckpointError, match="not finite"):
        load_checkpoint(mv.artifact)  # the stored artifact would be refused on load too


@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)
def test_weights_that_go_nan_after_a_passing_evaluation_are_never_promoted(
    session: Session, engine: Engine, champion: Any, settings_factory: Callable[..., Settings],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # A bug between evaluation and storage: the metrics (and so the gate) are fine, the weights are not.
    building, _token, snapshot = champion
    before = snapshot()
    real = tw.train_and_evaluate

    def poisoned(*args: Any, **kwargs: Any) -> Any:
        tm = real(*args, **kwargs)
        nan_weights(tm.model)
        return tm

    monkeypatch.setattr(tw, "train_and_evaluate", poisoned)
    run = run_in_process(engine, tiny(settings_factory), building.id, ["modnn"])
    assert snapshot() == before, (run.status, run.error, run.result)
    (mv,) = new_versions(session, building.id)
    assert mv.status == "rejected" and mv.policy_artifact is None
    check = next(c for c in mv.gate["checks"] if c["name"] == "artifact")
    assert check["passed"] is False and "not finite" in check["reason"], check
    assert mv.status_reason == "failed the gate: artifact"


def corrupt(kind: str, good: bytes) -> bytes:
    """Return a damaged copy of an artifact."""
    if kind == "truncated":
        return good[: len(good) // 2]
    if kind == "flipped bytes":
        mid = len(good) // 2
        return good[:mid] + bytes(b ^ 0xFF for b in good[mid : mid + 64]) + good[mid + 64 :]
    if kind == "not a checkpoint":
        return b"\x00" * 128
    if kind == "empty":
        return b""
    if kind == "non-finite weights":
        ck = torch.load(io.BytesIO(good), map_location="cpu", weights_only=True)

        def poison(obj: Any) -> Any:
            if torch.is_tensor(obj) and obj.is_floating_point():
                return torch.full_like(obj, float("nan"))
            if isinstance(obj, dict):
                return {k: poison(v) for k, v in obj.items()}
            return obj

        buf = io.BytesIO()
        torch.save(poison(ck), buf)
        return buf.getvalue()
    raise ValueError(kind)


CORRUPTIONS = ["truncated", "flipped bytes", "not a checkpoint", "empty", "non-finite weights"]


@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)  # the loading is backend-independent
@pytest.mark.parametrize("kind", CORRUPTIONS)
def test_corrupt_champion_artifact_is_detected_on_load_and_decisions_fall_back(
    app: Any, session: Session, champion: Any, kind: str
) -> None:
    building, token, _snapshot = champion
    champ = registry.get_champion(session, building_id=building.id)
    assert champ is not None
    session.execute(
        update(ModelVersion).where(ModelVersion.id == champ.id).values(policy_artifact=corrupt(kind, champ.policy_artifact or b""))
    )
    session.commit()
    at = session.scalar(select(func.max(Reading.ts)).where(Reading.building_id == building.id))
    assert at is not None  # decide the interval after the last reading: the champion is asked for
    with TestClient(app) as client:

        def decide() -> dict[str, Any]:
            response = client.get(f"/v1/buildings/{building.id}/decision", params={"at": at.isoformat()},
                                  headers={"Authorization": f"Bearer {token}"})
            assert response.status_code == 200, response.text
            body = response.json()
            assert body["source"] == "fallback" and 0.0 <= body["supply_airflow_m3s"] <= 0.16, body
            return body

        # While the load runs (in the background, which no decision waits for; the start-up warm-up may
        # still hold the CPU) decisions answer model_loading; then the failed load's reason, remembered,
        # for every decision.
        deadline = time.monotonic() + 30.0
        body = decide()
        while body["reason"].startswith("model_loading") and time.monotonic() < deadline:
            time.sleep(0.05)
            body = decide()
        for _ in range(2):
            assert body["reason"].startswith("model_unavailable: champion v1 could not be loaded"), body["reason"]
            body = decide()


def test_a_training_run_against_a_corrupt_champion_neither_crashes_nor_promotes(
    session: Session, engine: Engine, champion: Any, settings_factory: Callable[..., Settings]
) -> None:
    building, _token, snapshot = champion
    session.execute(update(ModelVersion).where(ModelVersion.building_id == building.id).values(artifact=b"garbage"))
    session.commit()
    before = snapshot()
    run = run_in_process(engine, tiny(settings_factory), building.id, ["modnn"])
    assert run.status == "succeeded", run.error  # the run completes and records what it found
    (mv,) = new_versions(session, building.id)
    check = next(c for c in mv.gate["checks"] if c["name"] == "champion_mae")
    assert check["passed"] is False and "does not load" in check["reason"], check
    assert mv.status == "rejected"
    assert snapshot() == before  # an admin decides (promote with force, or roll back)
