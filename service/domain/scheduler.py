"""The retraining scheduler: APScheduler jobs for the triggers, plus the training worker thread.

Jobs (APScheduler 3, ``BackgroundScheduler``, memory job store only):

- ``cron:<building>``: ``settings.retrain_cron`` in the building's time zone; queues a
  ``schedule`` run when there are readings newer than the last run's.
- ``data-trigger``: every ``trigger_poll_s``, the data trigger of every building (the readings
  endpoint also checks it right after each ingest commit, which is what makes it fire at the
  reading that completes the span; this job catches ingests by other means).
- ``sync-buildings``: every minute, adds the cron job of new buildings, drops deleted ones.

The worker (:class:`service.domain.worker.TrainingWorker`) runs in its own thread.

APScheduler's job store cannot be shared across processes, and nothing here relies on it:
any number of schedulers may run against one database. A trigger that fires in two
processes at once queues one run (the partial unique index refuses the second), and a run is
executed by the one worker whose claim succeeded.
"""

from __future__ import annotations

import functools
import logging
import threading
from collections.abc import Callable
from typing import Any, TypeVar
from zoneinfo import ZoneInfo

from apscheduler.schedulers.background import BackgroundScheduler
from apscheduler.triggers.cron import CronTrigger
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from service.config import Settings
from service.domain import training
from service.domain.worker import TrainingWorker
from service.storage.models import Building

logger = logging.getLogger(__name__)

SYNC_BUILDINGS_S = 60.0
F = TypeVar("F", bound=Callable[..., Any])


def job(fn: F) -> F:
    """Wrap a scheduler job: log a failure with the job's name instead of letting it escape."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except Exception:
            logger.exception("scheduler job %s failed", fn.__name__)
            return None

    return wrapper  # type: ignore[return-value]


def cron_trigger(expression: str, timezone: str) -> CronTrigger:
    """Return the APScheduler trigger of a crontab expression in a time zone (ValueError if invalid)."""
    return CronTrigger.from_crontab(expression, timezone=ZoneInfo(timezone))


CRON_OFF = frozenset({"", "off", "none"})  # MODNN_RETRAIN_CRON values that turn the cron schedule off


class Scheduler:
    """The triggers and the worker of one process; ``start()`` then ``shutdown()``."""

    def __init__(
        self,
        settings: Settings,
        sm: sessionmaker[Session],
        *,
        run_worker: bool = True,
        run_triggers: bool = True,
        worker: TrainingWorker | None = None,
    ) -> None:
        self.settings = settings
        self.sm = sm
        self.run_triggers = run_triggers
        self.worker = worker or (TrainingWorker(settings, sm) if run_worker else None)
        self._aps = BackgroundScheduler(job_defaults={"coalesce": True, "max_instances": 1, "misfire_grace_time": 300})
        self._thread: threading.Thread | None = None
        self._cron_buildings: set[str] = set()

    def start(self) -> None:
        """Start the jobs and the worker thread."""
        if self.run_triggers:
            if self.cron_enabled:
                cron_trigger(self.settings.retrain_cron, "UTC")  # an invalid expression fails here, loudly
            self._aps.add_job(self.sync_buildings, "interval", seconds=SYNC_BUILDINGS_S, id="sync-buildings")
            self._aps.add_job(
                self.check_data_triggers, "interval", seconds=self.settings.trigger_poll_s, id="data-trigger"
            )
            self.sync_buildings()
            self._aps.start()
        if self.worker is not None:
            self._thread = threading.Thread(target=self.worker.run_forever, name="training-worker", daemon=True)
            self._thread.start()
        logger.info(
            "scheduler started (triggers %s, worker %s)",
            "on" if self.run_triggers else "off",
            self.worker.owner if self.worker is not None else "off",
        )

    def shutdown(self, timeout_s: float = 30.0) -> None:
        """Stop the jobs, then the worker (a run in progress goes back to the queue)."""
        if self._aps.running:
            self._aps.shutdown(wait=True)
        if self.worker is not None:
            self.worker.stop_event.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                logger.warning("training worker did not stop within %.0f s", timeout_s)
        logger.info("scheduler stopped")

    # --- jobs ---------------------------------------------------------------------------------------

    @property
    def cron_enabled(self) -> bool:
        """Tell whether the cron schedule is on (MODNN_RETRAIN_CRON empty or "off" leaves only the data trigger)."""
        return self.settings.retrain_cron.strip().lower() not in CRON_OFF

    @job
    def sync_buildings(self) -> None:
        """Add the cron job of every building that has none, drop those of deleted buildings."""
        if not self.cron_enabled:
            return
        with self.sm() as session:
            found = {b.id: b.timezone for b in session.scalars(select(Building))}
        for building_id, tz in found.items():
            if building_id in self._cron_buildings:
                continue
            self._aps.add_job(
                self.scheduled_run,
                cron_trigger(self.settings.retrain_cron, tz),
                args=[building_id],
                id=f"cron:{building_id}",
                replace_existing=True,
            )
            self._cron_buildings.add(building_id)
        for building_id in self._cron_buildings - set(found):
            self._aps.remove_job(f"cron:{building_id}")
            self._cron_buildings.discard(building_id)

    def scheduled_run(self, building_id: str) -> None:
        """Queue a ``schedule`` run of a building if it has new readings (the cron job)."""
        try:
            with self.sm() as session:
                run = training.check_schedule(session, building_id=building_id, settings=self.settings)
            if run is not None and run.trigger == "schedule":
                logger.info("building %s: scheduled run %s queued", building_id, run.id)
        except Exception:
            logger.exception("scheduled run check of building %s failed", building_id)

    @job
    def check_data_triggers(self) -> None:
        """Check the data trigger of every building (one failing building does not stop the rest)."""
        with self.sm() as session:
            ids = list(session.scalars(select(Building.id)))
        for building_id in ids:
            try:
                with self.sm() as session:
                    training.data_trigger(session, building_id=building_id, settings=self.settings)
            except Exception:
                logger.exception("data trigger check of building %s failed", building_id)
