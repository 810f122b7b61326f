"""The scheduler in-process: cron jobs per building in its time zone, the data trigger job, the worker thread."""

from __future__ import annotations

import time
from collections.abc import Callable
from datetime import UTC, datetime

from sqlalchemy import Engine, select
from sqlalchemy.orm import Session

from service.config import Settings
from service.domain.scheduler import Scheduler, cron_trigger
from service.storage.db import make_sessionmaker
from service.storage.models import TrainingRun
from tests.registry.conftest import ingest, new_building
from tests.registry.test_execution import LOOSE_GATE


def test_cron_runs_in_the_building_time_zone() -> None:
    trigger = cron_trigger("0 2 * * *", "Etc/GMT+7")  # 02:00 at UTC-7
    now = datetime(2017, 6, 1, 12, 0, tzinfo=UTC)
    fire = trigger.get_next_fire_time(None, now)
    assert fire is not None and fire.astimezone(UTC) == datetime(2017, 6, 2, 9, 0, tzinfo=UTC)


def test_cron_off_leaves_only_the_data_trigger(
    session: Session, engine: Engine, tiny_settings: Callable[..., Settings]
) -> None:
    for value in ("", "off"):
        new_building(session, f"house {value!r}", "America/Denver")
        scheduler = Scheduler(tiny_settings(retrain_cron=value), make_sessionmaker(engine), run_worker=False)
        scheduler.sync_buildings()
        assert not scheduler.cron_enabled
        assert [j.id for j in scheduler._aps.get_jobs()] == []


def test_sync_buildings_adds_one_cron_job_per_building_and_the_job_queues_a_schedule_run(
    session: Session, engine: Engine, rc_records, tiny_settings: Callable[..., Settings]
) -> None:
    settings = tiny_settings(first_training_days=2, retrain_cron="30 1 * * *")
    a = new_building(session, "a", "America/Denver")
    b = new_building(session, "b", "Europe/Berlin")
    ingest(session, a.id, rc_records[:300])
    scheduler = Scheduler(settings, make_sessionmaker(engine), run_worker=False)
    scheduler.sync_buildings()
    jobs = {j.id: j for j in scheduler._aps.get_jobs()}
    assert {f"cron:{a.id}", f"cron:{b.id}"} <= set(jobs)
    assert str(jobs[f"cron:{b.id}"].trigger.timezone) == "Europe/Berlin"
    scheduler.scheduled_run(a.id)
    scheduler.scheduled_run(b.id)  # no readings: nothing queued
    runs = session.scalars(select(TrainingRun)).all()
    assert [(r.building_id, r.trigger) for r in runs] == [(a.id, "schedule")]


def test_in_process_scheduler_queues_on_data_and_its_worker_executes(
    session: Session, engine: Engine, rc_records, tiny_settings: Callable[..., Settings]
) -> None:
    settings = tiny_settings(**LOOSE_GATE, first_training_days=10, training_kinds="modnn", trigger_poll_s=0.3)
    b = new_building(session)
    scheduler = Scheduler(settings, make_sessionmaker(engine))
    scheduler.start()
    try:
        ingest(session, b.id, rc_records)  # not through the API: the scheduler's own job must notice
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            session.rollback()
            runs = session.scalars(select(TrainingRun)).all()
            if runs and runs[0].status in ("succeeded", "failed"):
                break
            time.sleep(0.2)
    finally:
        scheduler.shutdown()
    assert len(runs) == 1
    assert (runs[0].trigger, runs[0].status, runs[0].attempt) == ("data", "succeeded", 1), runs[0].error
    assert scheduler.worker is not None and scheduler.worker.executed == [runs[0].id]
