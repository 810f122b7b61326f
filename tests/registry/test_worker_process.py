"""The worker with real child processes: success, a child that raises, crashes, is killed, hangs; shutdown; lost lease.

Whatever happens to a run, the champion and the decisions already served stay as they were.
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from collections.abc import Callable

import pytest
from sqlalchemy import Engine, select, update
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session, sessionmaker

from service.config import Settings
from service.domain import registry, training
from service.domain.worker import TrainingWorker
from service.storage.base import utcnow
from service.storage.db import make_sessionmaker
from service.storage.models import Decision, ModelVersion, TrainingRun
from tests.registry.conftest import ingest, new_building
from tests.registry.test_execution import LOOSE_GATE


def child(code: str) -> list[str]:
    """A stand-in for the training child: a Python one-liner."""
    return [sys.executable, "-c", code]


@pytest.fixture(scope="session")
def champion_artifacts() -> tuple[bytes, bytes]:
    """A tiny ModNN and its control law, trained once (model and policy checkpoints)."""
    from service.ml.policy import PolicyConfig, train_policy
    from service.ml.train import TrainConfig, train_and_evaluate
    from tests.ml.rc_fake import simulate

    frame = simulate(days=10, seed=3)
    tm = train_and_evaluate(frame, "modnn", TrainConfig(max_epochs=1, train_stride=8, val_stride=8, test_stride=8))
    tp = train_policy(tm, frame, PolicyConfig(epochs=1, hidden_size=8, n_augment=0, stride=8))
    return tm.to_bytes(), tp.to_bytes()


@pytest.fixture
def with_champion(session: Session, champion_artifacts: tuple[bytes, bytes], rc_records):
    """A building with readings, a champion v1 and one served decision; returns (building id, snapshot)."""
    b = new_building(session)
    ingest(session, b.id, rc_records)
    now = utcnow()
    session.add(ModelVersion(
        building_id=b.id, version=1, kind="modnn", created_at=now, data_start=now, data_end=now, data_digest="0" * 64,
        config={}, metrics={"mae_c": 0.5}, history=[], gate={"passed": True, "checks": []}, status="champion",
        artifact=champion_artifacts[0], policy_artifact=champion_artifacts[1], promoted_at=now,
    ))
    session.add(Decision(building_id=b.id, ts=now.replace(microsecond=0), source="policy", model_version=1,
                         supply_airflow_m3s=0.1, setpoint_c=24.0, hvac_power_w=-1500.0, reason="champion v1"))
    session.commit()

    def snapshot() -> tuple[object, ...]:
        session.rollback()
        champ = registry.get_champion(session, building_id=b.id)
        assert champ is not None
        decisions = [(d.ts, d.source, d.model_version, d.supply_airflow_m3s, d.reason)
                     for d in session.scalars(select(Decision).where(Decision.building_id == b.id))]
        versions = [(mv.version, mv.status) for mv in registry.get_all(session, building_id=b.id)]
        return champ.id, champ.version, champ.status, champ.artifact, champ.policy_artifact, decisions, versions

    return b.id, snapshot


def queue(session: Session, building_id: str, kinds: list[str] | None = None) -> str:
    run = training.create(session, building_id=building_id, trigger="manual", requested_by="admin",
                          kinds=kinds or ["modnn"])
    return run.id


def finished(engine: Engine, run_id: str) -> TrainingRun:
    with make_sessionmaker(engine)() as s:
        run = s.get(TrainingRun, run_id)
        assert run is not None
        return run


def test_a_real_child_executes_the_run(session: Session, engine: Engine, rc_records,
                                       tiny_settings: Callable[..., Settings]) -> None:
    b = new_building(session)
    ingest(session, b.id, rc_records)
    run_id = queue(session, b.id)
    worker = TrainingWorker(tiny_settings(**LOOSE_GATE), make_sessionmaker(engine))
    assert worker.run_once() is True and worker.executed == [run_id]
    run = finished(engine, run_id)
    assert run.status == "succeeded", run.error
    assert run.result is not None and run.result["promoted_version"] == 1 and run.attempt == 1
    assert worker.run_once() is False  # nothing left


def test_a_child_that_raises_fails_the_run_readably(session: Session, engine: Engine, with_champion,
                                                    tiny_settings: Callable[..., Settings]) -> None:
    building_id, snapshot = with_champion
    before = snapshot()
    run_id = queue(session, building_id)
    settings = tiny_settings(**LOOSE_GATE, training_config={"no_such_field": 1})
    assert TrainingWorker(settings, make_sessionmaker(engine)).run_once()
    run = finished(engine, run_id)
    assert run.status == "failed" and run.finished_at is not None
    assert run.error is not None and run.error.startswith("TypeError:") and "no_such_field" in run.error
    assert snapshot() == before


@pytest.mark.parametrize(
    ("code", "expected"),
    [
        ("import os; os._exit(3)", "training process exited with code 3 without recording an outcome"),
        ("import os, signal; os.kill(os.getpid(), signal.SIGKILL)", "training process was killed by SIGKILL (out of memory?)"),
        ("raise MemoryError('torch wanted 40 GB')", "training process exited with code 1 without recording an outcome: MemoryError: torch wanted 40 GB"),
    ],
)
def test_a_crashed_child_fails_the_run_with_its_exit(session: Session, engine: Engine, with_champion,
                                                     tiny_settings: Callable[..., Settings], code: str, expected: str) -> None:
    building_id, snapshot = with_champion
    before = snapshot()
    run_id = queue(session, building_id)
    worker = TrainingWorker(tiny_settings(), make_sessionmaker(engine), command=child(code))
    assert worker.run_once()
    run = finished(engine, run_id)
    assert (run.status, run.error) == ("failed", expected)
    assert snapshot() == before
    assert training.get_active(session, building_id=building_id) is None  # never left running


def test_a_hanging_child_is_killed_at_the_timeout(session: Session, engine: Engine, with_champion,
                                                  tiny_settings: Callable[..., Settings]) -> None:
    building_id, snapshot = with_champion
    before = snapshot()
    run_id = queue(session, building_id)
    worker = TrainingWorker(tiny_settings(training_timeout_s=1.0), make_sessionmaker(engine),
                            command=child("import time; time.sleep(120)"))
    t0 = time.monotonic()
    assert worker.run_once()
    assert time.monotonic() - t0 < 15
    run = finished(engine, run_id)
    assert (run.status, run.error) == ("failed", "timed out after 1 s")
    assert snapshot() == before


def test_shutdown_gives_the_run_back_to_the_queue(session: Session, engine: Engine,
                                                  tiny_settings: Callable[..., Settings]) -> None:
    b = new_building(session)
    run_id = queue(session, b.id)
    worker = TrainingWorker(tiny_settings(), make_sessionmaker(engine), command=child("import time; time.sleep(120)"))
    thread = threading.Thread(target=worker.run_forever)
    thread.start()
    deadline = time.monotonic() + 10
    while finished(engine, run_id).status != "running" and time.monotonic() < deadline:
        time.sleep(0.05)
    worker.stop_event.set()
    thread.join(15)
    assert not thread.is_alive()
    run = finished(engine, run_id)
    assert (run.status, run.attempt, run.lease_owner) == ("queued", 0, None)
    assert run.progress == {"stage": "queued", "note": "worker shut down; re-queued"}


def _supervise_in_thread(session: Session, engine: Engine, settings: Settings, code: str
                         ) -> tuple[str, sessionmaker[Session], threading.Thread, list[str]]:
    """A queued run claimed by a worker whose child is ``code``, supervised in a thread (renewing its lease
    every ``settings.lease_s`` / 3); returns the run's id, a sessionmaker, the thread and its outcome."""
    run_id = queue(session, new_building(session).id)
    sm = make_sessionmaker(engine)
    worker = TrainingWorker(settings, sm, command=child(code))
    with sm() as s:
        claimed = training.claim_next(s, owner=worker.owner, lease_s=60)
        assert claimed is not None
    result: list[str] = []
    thread = threading.Thread(target=lambda: result.append(worker.supervise(claimed)))
    thread.start()
    return run_id, sm, thread, result


def test_a_lost_lease_kills_the_child_and_records_nothing(session: Session, engine: Engine,
                                                          tiny_settings: Callable[..., Settings]) -> None:
    run_id, sm, thread, result = _supervise_in_thread(session, engine, tiny_settings(lease_s=0.6),
                                                      "import time; time.sleep(120)")
    time.sleep(0.5)
    with sm() as s:  # another worker took the run over (as after an expiry)
        s.execute(update(TrainingRun).where(TrainingRun.id == run_id).values(lease_owner="someone-else"))
        s.commit()
    thread.join(15)
    assert result == ["lease_lost"]
    run = finished(engine, run_id)
    assert (run.status, run.lease_owner) == ("running", "someone-else")


def test_a_child_that_recorded_its_outcome_is_let_exit_not_killed(session: Session, engine: Engine,
                                                                   tiny_settings: Callable[..., Settings]) -> None:
    # Storing the outcome ends the lease, and the child takes a moment to exit after it (torch's
    # teardown): a renewal in that moment finds no lease, which is the run being over, not lost.
    run_id, sm, thread, result = _supervise_in_thread(session, engine, tiny_settings(lease_s=0.6),
                                                      "import time; time.sleep(1.5)")
    time.sleep(0.3)
    with sm() as s:  # what the child's training.finish stores
        run = s.get(TrainingRun, run_id)
        assert run is not None
        training.finish(s, run=run, result={"versions": []})
        s.commit()
    thread.join(15)
    assert result == ["succeeded"]
    assert finished(engine, run_id).status == "succeeded"


def test_a_lost_lease_whose_run_cannot_be_read_still_kills_the_child(session: Session, engine: Engine, monkeypatch,
                                                                     tiny_settings: Callable[..., Settings]) -> None:
    # The renewal finds no lease, then the database fails the read of whether the child recorded its
    # outcome: the child is killed, as for any lost lease (never left running unsupervised).
    real_sm = make_sessionmaker(engine)
    down = threading.Event()

    def sm() -> Session:
        if down.is_set():
            raise OperationalError("SELECT", {}, Exception("database is gone"))
        return real_sm()

    def renew_lease(*_a: object, **_k: object) -> bool:
        down.set()
        return False

    run_id = queue(session, new_building(session).id)
    worker = TrainingWorker(tiny_settings(lease_s=0.6), sm, command=child("import time; time.sleep(120)"))  # type: ignore[arg-type]
    with real_sm() as s:
        claimed = training.claim_next(s, owner=worker.owner, lease_s=60)
        assert claimed is not None
    monkeypatch.setattr(training, "renew_lease", renew_lease)
    t0 = time.monotonic()
    assert worker.supervise(claimed) == "lease_lost"
    assert time.monotonic() - t0 < 15
    assert finished(engine, run_id).status == "running"  # nothing recorded by this worker


def test_a_prestarted_child_executes_the_next_run_and_is_replaced(session: Session, engine: Engine, rc_records,
                                                                   tiny_settings: Callable[..., Settings]) -> None:
    # MODNN_TRAINING_PRESTART: the worker keeps a spare child started (its imports done); a claimed run
    # goes to it on stdin, and the loop starts another for the next run. Two runs in a row, both by spares.
    b = new_building(session)
    ingest(session, b.id, rc_records)
    worker = TrainingWorker(tiny_settings(training_prestart=True, worker_poll_s=0.1, **LOOSE_GATE),
                            make_sessionmaker(engine))
    spares: list[int] = []
    real_keep = worker._keep_spare

    def keep() -> None:
        real_keep()
        assert worker._spare is not None and worker._spare.alive()
        if not spares or spares[-1] != worker._spare.proc.pid:
            spares.append(worker._spare.proc.pid)

    worker._keep_spare = keep  # type: ignore[method-assign]
    thread = threading.Thread(target=worker.run_forever, daemon=True)
    thread.start()
    try:
        for _ in range(2):
            time.sleep(0.5)  # the spare starts before the run is queued
            run_id = queue(session, b.id)
            deadline = time.monotonic() + 240
            while finished(engine, run_id).status not in ("succeeded", "failed") and time.monotonic() < deadline:
                time.sleep(0.2)
            run = finished(engine, run_id)
            assert run.status == "succeeded", run.error
            assert run.result["stage_seconds"]["startup_cpu"] == 0.0  # started up before the run came
    finally:
        worker.stop_event.set()
        thread.join(30)
    assert not thread.is_alive()
    assert len(spares) >= 2  # one per run (and the next one's, started ahead, unless the stop came first)
    assert worker._spare is None  # the waiting spare was stopped with the worker


def test_a_spare_child_has_imported_what_a_run_imports_late() -> None:
    # A run's first optimiser makes torch import torch._dynamo (seconds of CPU); a spare child does it
    # before it is given the run, with the control law, the probes and the MPC.
    late = ("torch._dynamo", "service.ml.policy", "service.ml.probes", "service.ml.mpc_planner")

    def run(code: str) -> str:
        return subprocess.run([sys.executable, "-c", f"import sys, torch\nlate = {late!r}\n{code}"],
                              capture_output=True, text=True, check=True).stdout.strip()

    assert run("before = 'torch._dynamo' in sys.modules\n"
               "torch.optim.Adam([torch.nn.Parameter(torch.zeros(1))])\n"
               "print(before, 'torch._dynamo' in sys.modules)") == "False True"
    assert run("from service.domain import training_worker\n"
               "print('torch._dynamo' in sys.modules)\n"
               "training_worker._preload()\n"
               "print([m for m in late if m not in sys.modules])") == "False\n[]"
