"""A run executed in-process (the child's code path, without the child): versions, gate, champion, audit.

Tiny training on the RC fake; the gate's MMD/MAE limits are loosened so that the tiny ModNN passes
(its TRV is exactly 0 by construction) and the LSTM is rejected on the physics checks (TRV, the
dT/du search, TRV under probe sequences), which is what these tests are about. The real limits are
exercised by the end-to-end test on EnergyPlus data.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest
from sqlalchemy import Engine, select
from sqlalchemy.orm import Session

from service.config import Settings
from service.domain import registry, training
from service.domain.training_worker import actuator_cooling_w, data_digest, execute, frame_of, load_readings
from service.ml.policy import load_policy
from service.ml.train import TrainConfig, load_checkpoint
from service.storage.db import make_sessionmaker
from service.storage.models import Building, ModelVersion, TrainingRun
from tests.registry.conftest import ingest, new_building

LOOSE_GATE = {"gate_mmd_max": 1.0, "gate_mae_max_c": 5.0, "gate_champion_margin_c": 5.0}


def run_in_process(engine: Engine, settings: Settings, building_id: str, kinds: list[str], **kw: Any) -> TrainingRun:
    """Queue, claim and execute a run in this process; return the finished run."""
    sm = make_sessionmaker(engine)
    with sm() as s:
        run = training.create(s, building_id=building_id, trigger="manual", requested_by="admin", kinds=kinds, **kw)
        claimed = training.claim_next(s, owner="test-worker", lease_s=60)
        assert claimed is not None and claimed.id == run.id
    execute(sm, run_id=run.id, owner="test-worker", settings=settings)
    with sm() as s:
        done = s.get(TrainingRun, run.id)
        assert done is not None
        return done


@pytest.fixture
def loose(tiny_settings: Callable[..., Settings]) -> Settings:
    return tiny_settings(**LOOSE_GATE)


def versions(session: Session, building_id: str) -> dict[int, ModelVersion]:
    session.rollback()  # end the test session's read snapshot: the run wrote through other sessions
    return {mv.version: mv for mv in registry.get_all(session, building_id=building_id)}


def test_first_run_promotes_modnn_with_its_control_law_and_rejects_the_lstm(
    session: Session, engine: Engine, rc_records, loose: Settings
) -> None:
    b = new_building(session)
    ingest(session, b.id, rc_records)
    run = run_in_process(engine, loose, b.id, ["modnn", "lstm"])
    assert run.status == "succeeded", run.error
    assert run.result is not None and run.result["promoted_version"] == 1 and run.result["versions"] == [1, 2]
    assert run.progress is not None and run.progress["stage"] == "done"
    assert run.finished_at is not None and run.lease_owner is None
    # Where the run's wall time went, per stage (in process: no child start-up to report).
    stages = run.result["stage_seconds"]
    assert {"loading", "training modnn", "training lstm", "evaluating", "gating", "training policy"} <= set(stages)
    assert all(v >= 0 for v in stages.values()) and sum(stages.values()) <= run.result["seconds"] + 0.1

    vs = versions(session, b.id)
    modnn, lstm = vs[1], vs[2]
    assert (modnn.kind, modnn.status, lstm.kind, lstm.status) == ("modnn", "champion", "lstm", "rejected")
    assert modnn.metrics["trv_plus_ch"] == 0.0 and modnn.metrics["trv_minus_ch"] == 0.0
    assert modnn.gate["passed"] is True and modnn.gate["champion_version"] is None
    assert {c["name"] for c in modnn.gate["checks"]} == {"trv_plus_ch", "trv_minus_ch", "mmd", "mae_c", "jacobian_min",
                                                         "trv_probe_ch", "champion_mae"}
    failed = [c["name"] for c in lstm.gate["checks"] if not c["passed"]]
    assert failed == ["trv_plus_ch", "trv_minus_ch", "jacobian_min", "trv_probe_ch"]
    assert lstm.status_reason == "failed the gate: trv_plus_ch, trv_minus_ch, jacobian_min, trv_probe_ch"
    assert lstm.policy_artifact is None and modnn.promoted_at is not None

    # The data window and digest describe exactly the readings used.
    building = session.get(Building, b.id)
    rows = load_readings(session, building=building, start=None, end=None)  # type: ignore[arg-type]
    assert modnn.data_digest == data_digest(rows) == lstm.data_digest and len(modnn.data_digest) == 64
    assert (modnn.data_start, modnn.data_end) == (rows[0].ts, rows[-1].ts)
    assert modnn.config["max_epochs"] == 2 and modnn.config["model"]["hidden_size"] == 8
    # The checks beyond the data searched up to the building's air system at full airflow.
    frame = frame_of(rows, building.timezone)
    actuator_w = actuator_cooling_w(building, frame, TrainConfig.from_dict(modnn.config))  # type: ignore[arg-type]
    assert modnn.config["actuator_max_cooling_w"] == lstm.config["actuator_max_cooling_w"] == actuator_w
    assert actuator_w == pytest.approx(1206 * building.hvac_airflow_max_m3s  # type: ignore[union-attr]
                                       * (max(building.comfort_unoccupied_upper_c, frame.zone_temp_c.max())  # type: ignore[union-attr]
                                          - building.hvac_supply_air_temp_c), rel=0.25)  # type: ignore[union-attr]
    assert len(modnn.history) == 2 and {"train_loss", "val_loss"} <= set(modnn.history[0])

    # The champion's row rebuilds its model and its control law; the cheap lookup agrees.
    champ = registry.get_champion(session, building_id=b.id)
    assert champ is not None and champ.version == 1
    assert load_checkpoint(champ.artifact).kind == "modnn"
    assert champ.policy_artifact is not None and load_policy(champ.policy_artifact) is not None
    assert champ.policy_metrics is not None and "policy" in champ.policy_metrics
    assert registry.get_champion_version(session, building_id=b.id) == 1

    log = [(e.action, e.from_version, e.to_version, e.actor) for e in registry.get_audit(session, building_id=b.id)]
    assert log == [("reject", None, 2, "scheduler"), ("auto_promote", None, 1, "scheduler")]


def test_second_run_is_compared_with_the_champion_on_its_own_test_window(
    session: Session, engine: Engine, rc_records, loose: Settings, tiny_settings: Callable[..., Settings]
) -> None:
    b = new_building(session)
    ingest(session, b.id, rc_records)
    assert run_in_process(engine, loose, b.id, ["modnn"]).result["promoted_version"] == 1  # type: ignore[index]
    second = run_in_process(engine, loose, b.id, ["modnn"])
    assert second.status == "succeeded" and second.result["promoted_version"] == 2  # type: ignore[index]
    vs = versions(session, b.id)
    assert (vs[1].status, vs[2].status) == ("retired", "champion")
    check = next(c for c in vs[2].gate["checks"] if c["name"] == "champion_mae")
    assert vs[2].gate["champion_version"] == 1 and check["passed"]
    # Same data, same seed, same config: the champion's MAE on the new test windows is the new model's.
    assert vs[2].gate["champion_mae_c"] == pytest.approx(vs[1].metrics["mae_c"], rel=1e-6)
    assert check["threshold"] == pytest.approx(vs[1].metrics["mae_c"] + 5.0)

    # With no margin, a model worse than the champion is rejected and the champion stays.
    strict = tiny_settings(**{**LOOSE_GATE, "gate_champion_margin_c": 0.0, "training_max_epochs": 1})
    third = run_in_process(engine, strict, b.id, ["modnn"])
    assert third.status == "succeeded", third.error
    vs = versions(session, b.id)
    check = next(c for c in vs[3].gate["checks"] if c["name"] == "champion_mae")
    assert third.status == "succeeded" and third.result["promoted_version"] is None  # type: ignore[index]
    assert not check["passed"] and "worse than champion" in check["reason"]
    assert (vs[2].status, vs[3].status) == ("champion", "rejected")
    actions = [e.action for e in registry.get_audit(session, building_id=b.id)]
    assert actions == ["auto_promote", "auto_promote", "reject"]


def test_both_kinds_pass_the_better_mae_is_promoted(session: Session, engine: Engine, rc_records,
                                                      tiny_settings: Callable[..., Settings]) -> None:
    # A gate that lets anything through (TRV limit stays 0, so only a consistent LSTM could pass);
    # whatever passes, the choice is the pure choose_promotion on the stored metrics.
    settings = tiny_settings(**LOOSE_GATE)
    b = new_building(session)
    ingest(session, b.id, rc_records)
    run = run_in_process(engine, settings, b.id, ["lstm", "modnn"])
    vs = versions(session, b.id)
    expected = registry.choose_promotion(
        [registry.Candidate(key=v, kind=mv.kind, gate_passed=mv.gate["passed"], mae_c=mv.metrics["mae_c"])
         for v, mv in sorted(vs.items())]
    )
    assert expected is not None
    assert run.result["promoted_version"] == expected.key  # type: ignore[index]
    assert [v for v, mv in vs.items() if mv.status == "champion"] == [expected.key]


def test_policy_failure_leaves_the_model_unpromoted_with_the_reason(
    session: Session, engine: Engine, rc_records, tiny_settings: Callable[..., Settings]
) -> None:
    settings = tiny_settings(**LOOSE_GATE, policy_config={"no_such_field": 1})
    b = new_building(session)
    ingest(session, b.id, rc_records)
    run = run_in_process(engine, settings, b.id, ["modnn"])
    assert run.status == "succeeded" and run.result["promoted_version"] is None  # type: ignore[index]
    assert "control law training failed" in run.result["summary"]  # type: ignore[index]
    mv = versions(session, b.id)[1]
    assert mv.status == "candidate" and mv.policy_artifact is None and mv.gate["passed"]
    assert mv.status_reason is not None and "no_such_field" in mv.status_reason
    assert registry.get_champion(session, building_id=b.id) is None


def test_too_little_data_fails_readably_and_leaves_the_champion(
    session: Session, engine: Engine, rc_records, loose: Settings
) -> None:
    b = new_building(session)
    ingest(session, b.id, rc_records)
    run_in_process(engine, loose, b.id, ["modnn"])
    before = registry.get_champion(session, building_id=b.id)
    assert before is not None
    end = before.data_start.replace(hour=20)  # less than a day of readings
    failed = run_in_process(engine, loose, b.id, ["modnn"], data_start=before.data_start, data_end=end)
    assert failed.status == "failed"
    assert failed.error is not None and failed.error.startswith("not enough usable readings:")
    assert failed.progress is not None and failed.progress["stage"] == "failed"
    session.rollback()
    after = registry.get_champion(session, building_id=b.id)
    assert after is not None and (after.id, after.version, after.artifact) == (before.id, before.version, before.artifact)
    assert session.scalars(select(ModelVersion).where(ModelVersion.training_run_id == failed.id)).all() == []


def test_a_champion_changed_during_the_run_is_not_overridden(
    session: Session, engine: Engine, rc_records, loose: Settings, monkeypatch: pytest.MonkeyPatch
) -> None:
    from service.domain import training_worker

    b = new_building(session)
    ingest(session, b.id, rc_records)
    run_in_process(engine, loose, b.id, ["modnn", "lstm"])  # v1 champion, v2 rejected

    real_train_policy = training_worker.train_policy

    def admin_acts_meanwhile(tm, frame, building, settings, progress=None, init=None):  # type: ignore[no-untyped-def]
        with make_sessionmaker(engine)() as s:
            registry.promote(s, building_id=b.id, version=2, actor="admin", reason="meanwhile", force=True)
        return real_train_policy(tm, frame, building, settings, progress=progress, init=init)

    monkeypatch.setattr(training_worker, "train_policy", admin_acts_meanwhile)
    run = run_in_process(engine, loose, b.id, ["modnn"])
    vs = versions(session, b.id)
    assert run.status == "succeeded" and run.result["promoted_version"] is None  # type: ignore[index]
    assert (vs[2].status, vs[3].status) == ("champion", "candidate")
    assert vs[3].status_reason is not None and "champion changed to v2 during the run" in vs[3].status_reason
