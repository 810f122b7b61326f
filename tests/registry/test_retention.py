"""Model-version retention: which artifacts are kept, what pruning empties, what a pruned version refuses.

The rule (``registry.retained_versions``) is pure; pruning, and the refusals of a pruned version
(promote, forced promote, rollback, the dashboard's views), run on both backends; a real training
run applies retention in its own transaction.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from datetime import UTC, datetime

import pytest
from sqlalchemy import Engine, select
from sqlalchemy.orm import Session, undefer

from service.config import Settings
from service.domain import registry
from service.domain.errors import ConflictError
from service.domain.registry import retained_versions
from service.storage.models import ModelVersion
from tests.conftest import ADMIN_TOKEN
from tests.registry.conftest import ingest, new_building
from tests.registry.test_execution import LOOSE_GATE, run_in_process, versions

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from fastapi.testclient import TestClient

T = datetime(2024, 6, 1, tzinfo=UTC)
GATE_OK = {"passed": True, "checks": []}


def test_the_champion_the_newest_and_the_rollback_stack_keep_their_artifacts() -> None:
    assert retained_versions(range(1, 21), champion=7, rollback=[2, 5, 3, 6], keep=3) == {
        18, 19, 20,  # the newest three
        7,  # the champion
        6, 3, 5,  # the next three rollbacks' targets (the stack's top is its end)
    }
    # Repeated versions on the stack count once; a version no longer stored is not invented.
    assert retained_versions(range(3, 11), champion=10, rollback=[1, 4, 4, 9, 4], keep=2) == {9, 10, 4}
    assert retained_versions([1, 2, 3], champion=None, rollback=[], keep=1) == {3}
    assert retained_versions([1, 2, 3], champion=1, rollback=[2], keep=0) == {1, 2, 3}  # 0: keep all


def _version(session: Session, building_id: str, version: int, *, status: str, policy: bool) -> None:
    session.add(ModelVersion(
        building_id=building_id, version=version, kind="modnn", created_at=T, data_start=T, data_end=T,
        data_digest="0" * 64, config={}, metrics={"mae_c": 0.3}, history=[], gate=GATE_OK, status=status,
        artifact=b"weights-%d" % version, policy_artifact=b"law-%d" % version if policy else None,
        policy_metrics={"policy": {}} if policy else None,
    ))


def _artifacts(session: Session, building_id: str) -> dict[int, tuple[bytes, bytes | None, datetime | None]]:
    session.rollback()
    rows = session.scalars(
        select(ModelVersion).where(ModelVersion.building_id == building_id)
        .options(undefer(ModelVersion.artifact), undefer(ModelVersion.policy_artifact))
    ).all()
    return {mv.version: (mv.artifact, mv.policy_artifact, mv.artifacts_pruned_at) for mv in rows}


def _registry_of_eight(session: Session) -> str:
    """v1..v8 (odd versions without a control law); v1 -> v2 -> v4 -> v6 promoted, v6 the champion."""
    b = new_building(session)
    for v in range(1, 9):
        _version(session, b.id, v, status="retired" if v in (1, 2, 4) else "candidate", policy=v % 2 == 0)
    session.commit()
    for v in (1, 2, 4, 6):
        registry.promote(session, building_id=b.id, version=v, actor="admin", reason="test", force=v % 2 == 1)
    return b.id


def test_pruning_empties_the_artifacts_and_keeps_the_rows_and_the_audit(session: Session) -> None:
    building_id = _registry_of_eight(session)
    registry.lock_building(session, building_id=building_id)
    pruned = registry.prune_artifacts(session, building_id=building_id, keep=2, actor="scheduler", now=T)
    session.commit()
    # Kept: the champion v6, the newest v7 and v8, the next two rollbacks' targets v4 and v2.
    assert pruned == [1, 3, 5]
    stored = _artifacts(session, building_id)
    assert set(stored) == set(range(1, 9))  # every row stays
    for v in (1, 3, 5):
        assert stored[v] == (b"", None, T)  # no control law was trained on these: it stays None
    for v in (2, 4, 6, 8):
        assert stored[v] == (b"weights-%d" % v, b"law-%d" % v, None)
    assert stored[7] == (b"weights-7", None, None)
    entry = registry.get_audit(session, building_id=building_id)[-1]
    assert (entry.action, entry.actor, entry.from_version, entry.to_version) == ("prune", "scheduler", None, None)
    assert "v1, v3, v5" in entry.reason and "MODNN_MODEL_KEEP_ARTIFACTS=2" in entry.reason
    assert registry.rollback_target(registry.get_audit(session, building_id=building_id)) == 4  # prune is not a move

    # Again: nothing new to prune, no new audit entry. keep=1 then prunes v2 and v7 (a control law: b"").
    n_entries = len(registry.get_audit(session, building_id=building_id))
    registry.lock_building(session, building_id=building_id)
    assert registry.prune_artifacts(session, building_id=building_id, keep=2, actor="scheduler") == []
    assert len(registry.get_audit(session, building_id=building_id)) == n_entries
    assert registry.prune_artifacts(session, building_id=building_id, keep=1, actor="scheduler") == [2, 7]
    session.commit()
    stored = _artifacts(session, building_id)
    assert stored[2][:2] == (b"", b"") and stored[7][:2] == (b"", None) and stored[4][0] == b"weights-4"
    assert registry.prune_artifacts(session, building_id=building_id, keep=0, actor="scheduler") == []


def test_a_pruned_version_is_neither_promoted_nor_rolled_back_to(session: Session) -> None:
    building_id = _registry_of_eight(session)
    registry.lock_building(session, building_id=building_id)
    registry.prune_artifacts(session, building_id=building_id, keep=1, actor="scheduler", now=T)  # keeps 8, 6, 4
    session.commit()
    for force in (False, True):
        with pytest.raises(ConflictError, match="emptied by retention") as refused:
            registry.promote(session, building_id=building_id, version=2, actor="admin", reason="x", force=force)
        assert refused.value.details[0].field == "artifact"
    assert registry.rollback(session, building_id=building_id, actor="admin").version == 4  # kept: fine
    with pytest.raises(ConflictError, match="v2's artifacts were emptied by retention.*rolled back to"):
        registry.rollback(session, building_id=building_id, actor="admin")
    assert registry.get_champion_version(session, building_id=building_id) == 4  # nothing changed


def test_the_api_shows_pruned_versions_and_refuses_their_views(
    session: Session, engine: Engine, tiny_settings: Callable[..., Settings]
) -> None:
    from service.api.app import create_app

    building_id = _registry_of_eight(session)
    registry.lock_building(session, building_id=building_id)
    registry.prune_artifacts(session, building_id=building_id, keep=1, actor="scheduler", now=T)
    session.commit()
    admin = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
    base = f"/v1/buildings/{building_id}"
    with TestClient(create_app(tiny_settings(), engine=engine)) as api:
        listed = {m["version"]: m for m in api.get(f"{base}/models", headers=admin).json()["models"]}
        assert {v for v, m in listed.items() if m["artifacts_pruned_at"] is not None} == {1, 2, 3, 5, 7}
        assert listed[2]["has_policy"] is True and listed[2]["metrics"] == {"mae_c": 0.3}  # a law was trained
        assert datetime.fromisoformat(api.get(f"{base}/models/3", headers=admin).json()["artifacts_pruned_at"]) == T
        for path in ("jacobian", "consistency", "predictions"):
            r = api.get(f"{base}/models/3/{path}", headers=admin)
            assert r.status_code == 409 and "emptied by retention" in r.json()["error"]["message"], (path, r.text)
        r = api.post(f"{base}/models/2/promote", json={"force": True, "reason": "want it back"}, headers=admin)
        assert r.status_code == 409 and r.json()["error"]["details"] == [
            {"row": None, "field": "artifact", "reason": "emptied by retention"}]
        assert api.get(f"{base}/audit", headers=admin).json()["entries"][-1]["action"] == "prune"


def test_a_training_run_applies_retention_in_its_own_transaction(
    session: Session, engine: Engine, rc_records, tiny_settings: Callable[..., Settings]
) -> None:
    settings = tiny_settings(**LOOSE_GATE, model_keep_artifacts=1)
    b = new_building(session)
    ingest(session, b.id, rc_records)
    first = run_in_process(engine, settings, b.id, ["modnn", "lstm"])
    assert first.status == "succeeded" and first.result["promoted_version"] == 1  # type: ignore[index]
    assert all(mv.artifacts_pruned_at is None for mv in versions(session, b.id).values())  # v1 champion, v2 newest
    second = run_in_process(engine, settings, b.id, ["modnn"])
    assert second.status == "succeeded" and second.result["promoted_version"] == 3  # type: ignore[index]
    # v3 the champion and the newest, v1 the rollback's target: the rejected LSTM v2 is pruned.
    stored = _artifacts(session, b.id)
    assert stored[2][0] == b"" and stored[2][2] is not None and stored[2][2] == second.finished_at
    assert stored[1][0] != b"" and stored[3][0] != b"" and stored[3][1]
    log = registry.get_audit(session, building_id=b.id)
    assert [e.action for e in log] == ["reject", "auto_promote", "auto_promote", "prune"]
    assert registry.rollback(session, building_id=b.id, actor="admin").version == 1
