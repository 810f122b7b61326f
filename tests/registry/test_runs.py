"""Training runs in the database: one active run per building, claims, leases, expiry, on SQLite and Postgres."""

from __future__ import annotations

from datetime import timedelta

import pytest
from sqlalchemy import Engine, text, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from service.domain import training
from service.domain.errors import ConflictError, InvalidInputError
from service.storage.base import utcnow
from service.storage.db import make_sessionmaker
from service.storage.models import TrainingRun
from tests.registry.conftest import ingest, new_building


def test_one_active_run_per_building_and_the_conflict_names_it(session: Session, rc_records, tiny_settings) -> None:
    b = new_building(session)
    ingest(session, b.id, rc_records[:200])
    run = training.create(session, building_id=b.id, trigger="manual", requested_by="admin", kinds=["modnn"])
    assert run.status == "queued" and run.attempt == 0
    assert run.data_end is not None and run.data_end.isoformat() == "2017-06-03T09:00:00+00:00"  # the 200th reading, 02:00 local
    with pytest.raises(ConflictError) as caught:
        training.create(session, building_id=b.id, trigger="manual", requested_by="admin", kinds=["lstm"])
    assert run.id in caught.value.message
    assert caught.value.details[0].reason == run.id
    other = new_building(session, "other")
    assert training.create(session, building_id=other.id, trigger="data", requested_by="scheduler", kinds=["modnn"])


def test_the_database_itself_refuses_a_second_active_run(session: Session, engine: Engine) -> None:
    b = new_building(session)
    training.create(session, building_id=b.id, trigger="manual", requested_by="admin", kinds=["modnn"])
    with pytest.raises(IntegrityError), engine.begin() as conn:
        conn.execute(
            text(
                "INSERT INTO training_runs (id, building_id, status, trigger, kinds, requested_by, created_at, attempt) "
                "VALUES ('x', :b, 'running', 'manual', '[]', 'admin', :now, 0)"
            ),
            {"b": b.id, "now": utcnow().replace(tzinfo=None)},
        )


def test_kinds_and_window_are_checked(session: Session) -> None:
    b = new_building(session)
    with pytest.raises(InvalidInputError, match="kinds"):
        training.create(session, building_id=b.id, trigger="manual", requested_by="admin", kinds=["gpt"])
    with pytest.raises(InvalidInputError, match="kinds"):
        training.create(session, building_id=b.id, trigger="manual", requested_by="admin", kinds=[])
    now = utcnow()
    with pytest.raises(InvalidInputError, match="data_start"):
        training.create(session, building_id=b.id, trigger="manual", requested_by="admin", kinds=["modnn"],
                        data_start=now, data_end=now)


def test_claim_is_exclusive_and_takes_the_oldest(session: Session, engine: Engine) -> None:
    first = new_building(session, "a")
    second = new_building(session, "b")
    r1 = training.create(session, building_id=first.id, trigger="manual", requested_by="admin", kinds=["modnn"])
    r2 = training.create(session, building_id=second.id, trigger="manual", requested_by="admin", kinds=["modnn"])
    sm = make_sessionmaker(engine)
    with sm() as s1, sm() as s2:
        got1 = training.claim_next(s1, owner="w1", lease_s=60)
        got2 = training.claim_next(s2, owner="w2", lease_s=60)
    with sm() as s3:
        assert training.claim_next(s3, owner="w3", lease_s=60) is None
    assert got1 is not None and got2 is not None
    assert (got1.id, got2.id) == (r1.id, r2.id)
    assert got1.status == "running" and got1.lease_owner == "w1" and got1.attempt == 1
    assert got1.started_at is not None and got1.lease_expires_at is not None


def test_lease_renewal_expiry_requeue_then_failure(session: Session, engine: Engine) -> None:
    b = new_building(session)
    run = training.create(session, building_id=b.id, trigger="manual", requested_by="admin", kinds=["modnn"])
    sm = make_sessionmaker(engine)
    with sm() as s:
        training.claim_next(s, owner="w1", lease_s=60)
        assert training.renew_lease(s, run_id=run.id, owner="w1", lease_s=60)
        assert not training.renew_lease(s, run_id=run.id, owner="intruder", lease_s=60)
        assert training.reap_expired(s, max_attempts=2) == []  # not expired yet
        later = utcnow() + timedelta(seconds=120)
        assert training.reap_expired(s, max_attempts=2, now=later) == [(run.id, "queued")]
        assert not training.write_progress(s, run_id=run.id, owner="w1", progress={"stage": "x"})  # lease gone
        again = training.claim_next(s, owner="w2", lease_s=60)
        assert again is not None and again.id == run.id and again.attempt == 2
        assert training.reap_expired(s, max_attempts=2, now=utcnow() + timedelta(seconds=120)) == [(run.id, "failed")]
        s.expire_all()
        failed = s.get(TrainingRun, run.id)
        assert failed is not None and failed.status == "failed" and failed.finished_at is not None
        assert failed.error is not None and "training worker lost" in failed.error and "attempt 2 of 2" in failed.error


def test_release_puts_the_run_back_without_counting_the_attempt(session: Session, engine: Engine) -> None:
    b = new_building(session)
    run = training.create(session, building_id=b.id, trigger="manual", requested_by="admin", kinds=["modnn"])
    with make_sessionmaker(engine)() as s:
        training.claim_next(s, owner="w1", lease_s=60)
        assert training.release(s, run_id=run.id, owner="w1", note="shutting down")
        s.expire_all()
        back = s.get(TrainingRun, run.id)
        assert back is not None and back.status == "queued" and back.attempt == 0 and back.lease_owner is None


def test_fail_only_by_the_lease_holder(session: Session, engine: Engine) -> None:
    b = new_building(session)
    run = training.create(session, building_id=b.id, trigger="manual", requested_by="admin", kinds=["modnn"])
    with make_sessionmaker(engine)() as s:
        training.claim_next(s, owner="w1", lease_s=60)
        assert not training.fail(s, run_id=run.id, owner="w2", error="nope")
        assert training.fail(s, run_id=run.id, owner="w1", error="ValueError: boom")
        s.expire_all()
        got = s.get(TrainingRun, run.id)
        assert got is not None and got.status == "failed" and got.error == "ValueError: boom"
    # A finished run no longer blocks a new one.
    assert training.create(session, building_id=b.id, trigger="manual", requested_by="admin", kinds=["modnn"])


def test_data_trigger_fires_once_at_the_completing_reading(session: Session, rc_records, tiny_settings) -> None:
    settings = tiny_settings(first_training_days=2, retrain_every_days=1)
    b = new_building(session)
    ingest(session, b.id, rc_records[: 2 * 96 - 1])
    assert training.check_data_trigger(session, building_id=b.id, settings=settings) is None
    ingest(session, b.id, rc_records[2 * 96 - 1 : 2 * 96])
    run = training.check_data_trigger(session, building_id=b.id, settings=settings)
    assert run is not None and run.trigger == "data" and run.requested_by == "scheduler"
    assert run.data_end.isoformat() == "2017-06-03T07:00:00+00:00"  # type: ignore[union-attr]  # 00:00 local, day 3
    # The same run is reported while it is active; no second one.
    assert training.check_data_trigger(session, building_id=b.id, settings=settings).id == run.id  # type: ignore[union-attr]
    session.execute(update(TrainingRun).values(status="succeeded"))
    session.commit()
    ingest(session, b.id, rc_records[2 * 96 : 3 * 96 - 1])
    assert training.check_data_trigger(session, building_id=b.id, settings=settings) is None
    ingest(session, b.id, rc_records[3 * 96 - 1 : 3 * 96])
    again = training.check_data_trigger(session, building_id=b.id, settings=settings)
    assert again is not None and again.id != run.id


def test_schedule_queues_only_with_new_readings(session: Session, rc_records, tiny_settings) -> None:
    settings = tiny_settings(first_training_days=2)
    b = new_building(session)
    ingest(session, b.id, rc_records[:96])
    assert training.check_schedule(session, building_id=b.id, settings=settings) is None  # too few for a first run
    ingest(session, b.id, rc_records[96:300])
    run = training.check_schedule(session, building_id=b.id, settings=settings)
    assert run is not None and run.trigger == "schedule"
    assert training.check_schedule(session, building_id=b.id, settings=settings) is None  # one is active
    session.execute(update(TrainingRun).values(status="succeeded"))
    session.commit()
    assert training.check_schedule(session, building_id=b.id, settings=settings) is None  # nothing new
    ingest(session, b.id, rc_records[300:301])
    assert training.check_schedule(session, building_id=b.id, settings=settings) is not None
