"""Training runs: queueing, the data and schedule triggers, claims under a lease, and outcomes.

A run's life: ``queued`` (a row) -> ``running`` (claimed by one worker, with a lease it renews)
-> ``succeeded`` or ``failed`` (with a readable ``error``). Nothing here imports torch: the
API and the scheduler use this module; the training itself runs in a child process
(:mod:`service.domain.training_worker`) supervised by :mod:`service.domain.worker`.

One run per building at a time, across processes and replicas, is held by the database: a
partial unique index on ``training_runs(building_id) WHERE status IN ('queued', 'running')``.
Claiming is ``SELECT ... FOR UPDATE SKIP LOCKED`` of the oldest queued run on Postgres, and on
SQLite a conditional ``UPDATE ... WHERE status = 'queued'`` checked by its rowcount (inside
``BEGIN IMMEDIATE``). A running run whose lease expired (its worker died) is re-queued with the
next attempt, or failed after ``training_max_attempts``, by whichever worker sees it first.

A run's readings are fixed when it is queued: ``data_end`` is the latest reading at that time
unless the caller gave one, so a run trains on the same data however long it waits, and the
data trigger measures "new days" from where the last run stopped.
"""

from __future__ import annotations

import logging
import uuid
from collections.abc import Sequence
from datetime import datetime, timedelta
from typing import Any, NamedTuple

from sqlalchemy import bindparam, func, literal_column, select, true, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from service.config import MODEL_KINDS, Settings
from service.domain.errors import ConflictError, ErrorDetail, InvalidInputError, NotFoundError
from service.storage.base import utcnow
from service.storage.db import begin_write
from service.storage.driver import DriverStatement
from service.storage.models import ACTIVE_RUN_STATUSES, ModelVersion, Reading, TrainingRun

logger = logging.getLogger(__name__)

STEP = timedelta(minutes=15)  # one reading covers the 15 minutes ending at its timestamp
SCHEDULER_ACTOR = "scheduler"  # requested_by / audit actor of what the scheduler does


# --- pure rules ---------------------------------------------------------------------------------------


def data_trigger_end(
    *,
    first_ts: datetime | None,
    latest_ts: datetime | None,
    last_run_end: datetime | None,
    every_days: float,
    first_days: float,
) -> datetime | None:
    """Return the timestamp of the reading that completes the data trigger's span, if it has arrived.

    Without a previous run the span is the first ``first_days`` (the first reading covers the 15
    minutes before its timestamp, so 14 days from 00:15 complete at 00:00 14 days later); after a
    run that trained up to ``last_run_end``, the next ``every_days``. The run trains up to exactly
    that reading, however the readings were batched, so the same data gives the same run.
    """
    if first_ts is None or latest_ts is None:
        return None
    if last_run_end is None:
        end = first_ts + timedelta(days=first_days) - STEP
    else:
        end = last_run_end + timedelta(days=every_days)
    return end if latest_ts >= end else None


def check_kinds(kinds: Sequence[str]) -> list[str]:
    """Return ``kinds`` as a list if they are distinct known model kinds, else raise InvalidInputError."""
    kinds = list(kinds)
    bad = [k for k in kinds if k not in MODEL_KINDS]
    if not kinds or bad or len(set(kinds)) != len(kinds):
        reason = f"must be distinct names from {', '.join(MODEL_KINDS)}"
        raise InvalidInputError(f"invalid model kinds {kinds!r}: {reason}", [ErrorDetail(field="kinds", reason=reason)])
    return kinds


# --- queries -------------------------------------------------------------------------------------------


def get(session: Session, *, run_id: str, building_id: str | None = None) -> TrainingRun:
    """Return the run (of that building, if given), or raise NotFoundError."""
    run = session.get(TrainingRun, run_id)
    if run is None or (building_id is not None and run.building_id != building_id):
        raise NotFoundError(f"training run {run_id!r} not found")
    return run


def get_all(session: Session, *, building_id: str, limit: int = 100, offset: int = 0) -> Sequence[TrainingRun]:
    """Return the building's runs, newest first."""
    stmt = (
        select(TrainingRun)
        .where(TrainingRun.building_id == building_id)
        .order_by(TrainingRun.created_at.desc(), TrainingRun.id)
        .limit(limit)
        .offset(offset)
    )
    return session.scalars(stmt).all()


def get_active(session: Session, *, building_id: str) -> TrainingRun | None:
    """Return the building's queued or running run, or None."""
    stmt = select(TrainingRun).where(
        TrainingRun.building_id == building_id, TrainingRun.status.in_(ACTIVE_RUN_STATUSES)
    )
    return session.scalars(stmt).first()


def get_last(session: Session, *, building_id: str) -> TrainingRun | None:
    """Return the building's most recently queued run, or None."""
    stmt = (
        select(TrainingRun)
        .where(TrainingRun.building_id == building_id)
        .order_by(TrainingRun.created_at.desc())
        .limit(1)
    )
    return session.scalars(stmt).first()


def versions_of(session: Session, *, run_ids: Sequence[str]) -> dict[str, list[ModelVersion]]:
    """Return the model versions each run produced (artifacts not loaded), by run id."""
    out: dict[str, list[ModelVersion]] = {run_id: [] for run_id in run_ids}
    if not run_ids:
        return out
    stmt = select(ModelVersion).where(ModelVersion.training_run_id.in_(list(run_ids))).order_by(ModelVersion.version)
    for mv in session.scalars(stmt):
        out.setdefault(mv.training_run_id or "", []).append(mv)
    return out


# The building's first and latest reading: each its own min / max subquery, so each is one seek of the
# primary key (``min(ts), max(ts)`` in one SELECT makes SQLite read every reading of the building, on
# every readings POST).
_BUILDING = bindparam("building_id")
_FIRST_TS = select(func.min(Reading.ts)).where(Reading.building_id == _BUILDING).scalar_subquery()
_LATEST_TS = select(func.max(Reading.ts)).where(Reading.building_id == _BUILDING).scalar_subquery()
_READINGS_SPAN = select(_FIRST_TS.label("first_ts"), _LATEST_TS.label("latest_ts"))
# What the data trigger reads, in one statement of index lookups: the building's first and latest
# reading and its newest run (the (building_id, created_at) index), NULLs without one.
_NEWEST_RUN = (
    select(TrainingRun.id, TrainingRun.status, TrainingRun.data_end)
    .where(TrainingRun.building_id == _BUILDING)
    .order_by(TrainingRun.created_at.desc())
    .limit(1)
    .subquery("newest_run")
)
_TRIGGER_STATE = DriverStatement(
    select(
        _FIRST_TS.label("first_ts"),
        _LATEST_TS.label("latest_ts"),
        _NEWEST_RUN.c.id,
        _NEWEST_RUN.c.status,
        _NEWEST_RUN.c.data_end,
    ).select_from(select(literal_column("1").label("one")).subquery("one").outerjoin(_NEWEST_RUN, true()))
)


def readings_span(session: Session, *, building_id: str) -> tuple[datetime | None, datetime | None]:
    """Return the first and latest reading timestamps of the building (two seeks of the primary key)."""
    row = session.execute(_READINGS_SPAN, {"building_id": building_id}).one()
    return row[0], row[1]


# --- queueing --------------------------------------------------------------------------------------------


def create(
    session: Session,
    *,
    building_id: str,
    trigger: str,
    requested_by: str,
    kinds: Sequence[str],
    data_start: datetime | None = None,
    data_end: datetime | None = None,
) -> TrainingRun:
    """Queue a run; raise ConflictError (naming the active run) if the building already has one.

    Without ``data_end`` the run trains on readings up to the latest one stored now.
    """
    kinds = check_kinds(kinds)
    if data_start is not None and data_end is not None and data_start >= data_end:
        raise InvalidInputError(
            "data_start must be before data_end", [ErrorDetail(field="data_start", reason="must be before data_end")]
        )
    begin_write(session)
    active = get_active(session, building_id=building_id)
    if active is not None:
        session.rollback()
        raise _conflict(building_id, active)
    if data_end is None:
        _, data_end = readings_span(session, building_id=building_id)
    run = TrainingRun(
        id=str(uuid.uuid4()),
        building_id=building_id,
        status="queued",
        trigger=trigger,
        kinds=kinds,
        requested_by=requested_by,
        data_start=data_start,
        data_end=data_end,
        created_at=utcnow(),
        attempt=0,
        progress={"stage": "queued"},
    )
    session.add(run)
    try:
        session.commit()
    except IntegrityError:
        # Another process queued one between our check and our insert: the partial unique index said no.
        session.rollback()
        active = get_active(session, building_id=building_id)
        if active is None:
            raise
        raise _conflict(building_id, active) from None
    logger.info("building %s: queued %s training run %s (%s)", building_id, trigger, run.id, ",".join(kinds))
    return run


def _conflict(building_id: str, active: TrainingRun) -> ConflictError:
    return ConflictError(
        f"building {building_id!r} already has a {active.status} training run {active.id}",
        [ErrorDetail(field="training_run_id", reason=active.id)],
    )


class RunRef(NamedTuple):
    """A training run as the readings answer names it (``training_run``: id and status)."""

    id: str
    status: str


def data_trigger(session: Session, *, building_id: str, settings: Settings) -> RunRef | None:
    """Queue a ``data`` run if the data trigger is due; return the building's active run (or None).

    Cheap enough to call after every readings commit: one statement of three index lookups when
    nothing is due (:data:`_TRIGGER_STATE`), run on the driver's cursor.
    """
    first, latest, run_id, status, data_end = _TRIGGER_STATE.rows(
        session.connection(), {"building_id": building_id}, typed=True
    )[0]
    # The newest run is the active one if there is any: no run can be queued while one is active.
    if run_id is not None and status in ACTIVE_RUN_STATUSES:
        return RunRef(run_id, status)
    end = data_trigger_end(
        first_ts=first,
        latest_ts=latest,
        last_run_end=data_end,
        every_days=settings.retrain_every_days,
        first_days=settings.first_training_days,
    )
    if end is None:
        return None
    run = _enqueue_quietly(session, building_id=building_id, trigger="data", settings=settings, data_end=end)
    return None if run is None else RunRef(run.id, run.status)


def check_data_trigger(session: Session, *, building_id: str, settings: Settings) -> TrainingRun | None:
    """:func:`data_trigger`, answering the active run as its ORM row (or None)."""
    ref = data_trigger(session, building_id=building_id, settings=settings)
    return None if ref is None else session.get(TrainingRun, ref.id)


def check_schedule(session: Session, *, building_id: str, settings: Settings) -> TrainingRun | None:
    """Queue a ``schedule`` run if there are readings newer than the last run's; return it (or None).

    Before any run, the first-training span (``first_training_days``) must be there as well.
    """
    if get_active(session, building_id=building_id) is not None:
        return None
    first, latest = readings_span(session, building_id=building_id)
    if latest is None:
        return None
    last = get_last(session, building_id=building_id)
    if last is None or last.data_end is None:
        if data_trigger_end(
            first_ts=first, latest_ts=latest, last_run_end=None, every_days=0, first_days=settings.first_training_days
        ) is None:
            return None
    elif latest <= last.data_end:
        return None
    return _enqueue_quietly(session, building_id=building_id, trigger="schedule", settings=settings, data_end=latest)


def _enqueue_quietly(
    session: Session, *, building_id: str, trigger: str, settings: Settings, data_end: datetime | None
) -> TrainingRun | None:
    try:
        return create(
            session,
            building_id=building_id,
            trigger=trigger,
            requested_by=SCHEDULER_ACTOR,
            kinds=settings.training_kinds,
            data_end=data_end,
        )
    except ConflictError:
        return get_active(session, building_id=building_id)  # another process was first: that run it is


# --- claims and leases --------------------------------------------------------------------------------------


def claim_next(session: Session, *, owner: str, lease_s: float) -> TrainingRun | None:
    """Claim the oldest queued run for ``owner`` (status running, lease set, attempt + 1); or None."""
    # A plain read first: an idle worker polls every second and should not take SQLite's write lock for it.
    if session.scalars(select(TrainingRun.id).where(TrainingRun.status == "queued").limit(1)).first() is None:
        session.rollback()
        return None
    begin_write(session)
    postgres = session.get_bind().dialect.name == "postgresql"
    stmt = select(TrainingRun.id).where(TrainingRun.status == "queued").order_by(TrainingRun.created_at).limit(5)
    if postgres:
        stmt = stmt.limit(1).with_for_update(skip_locked=True)
    candidates = list(session.scalars(stmt))
    now = utcnow()
    for run_id in candidates:
        result = session.execute(
            update(TrainingRun)
            .where(TrainingRun.id == run_id, TrainingRun.status == "queued")
            .values(
                status="running",
                lease_owner=owner,
                lease_expires_at=now + timedelta(seconds=lease_s),
                heartbeat_at=now,
                started_at=func.coalesce(TrainingRun.started_at, now),
                attempt=TrainingRun.attempt + 1,
                progress={"stage": "starting"},
            )
            .execution_options(synchronize_session=False)
        )
        if result.rowcount == 1:  # type: ignore[attr-defined]
            session.commit()
            run = session.get(TrainingRun, run_id, populate_existing=True)
            assert run is not None
            logger.info("worker %s claimed training run %s (attempt %d)", owner, run_id, run.attempt)
            return run
    session.commit()
    return None


def renew_lease(session: Session, *, run_id: str, owner: str, lease_s: float) -> bool:
    """Extend ``owner``'s lease on a running run; False if the run is no longer its own."""
    begin_write(session)
    now = utcnow()
    result = session.execute(
        update(TrainingRun)
        .where(TrainingRun.id == run_id, TrainingRun.lease_owner == owner, TrainingRun.status == "running")
        .values(lease_expires_at=now + timedelta(seconds=lease_s), heartbeat_at=now)
        .execution_options(synchronize_session=False)
    )
    session.commit()
    return bool(result.rowcount == 1)  # type: ignore[attr-defined]


def write_progress(session: Session, *, run_id: str, owner: str, progress: dict[str, Any]) -> bool:
    """Store the run's progress; False if the run is no longer ``owner``'s (lease lost)."""
    begin_write(session)
    result = session.execute(
        update(TrainingRun)
        .where(TrainingRun.id == run_id, TrainingRun.lease_owner == owner, TrainingRun.status == "running")
        .values(progress=progress)
        .execution_options(synchronize_session=False)
    )
    session.commit()
    return bool(result.rowcount == 1)  # type: ignore[attr-defined]


def fail(session: Session, *, run_id: str, owner: str | None, error: str) -> bool:
    """Mark a running run failed with ``error`` (only if ``owner`` still holds it, when given)."""
    begin_write(session)
    conditions = [TrainingRun.id == run_id, TrainingRun.status.in_(ACTIVE_RUN_STATUSES)]
    if owner is not None:
        conditions.append(TrainingRun.lease_owner == owner)
    run = session.scalars(select(TrainingRun).where(*conditions)).first()
    progress = dict(run.progress or {}) if run is not None else {}
    progress["stage"] = "failed"
    result = session.execute(
        update(TrainingRun)
        .where(*conditions)
        .values(
            status="failed",
            error=error[:4000],
            finished_at=utcnow(),
            lease_owner=None,
            lease_expires_at=None,
            progress=progress,
        )
        .execution_options(synchronize_session=False)
    )
    session.commit()
    done = bool(result.rowcount == 1)  # type: ignore[attr-defined]
    if done:
        logger.warning("training run %s failed: %s", run_id, error)
    return done


def release(session: Session, *, run_id: str, owner: str, note: str) -> bool:
    """Give a running run back to the queue (a clean shutdown); the attempt is not counted."""
    begin_write(session)
    result = session.execute(
        update(TrainingRun)
        .where(TrainingRun.id == run_id, TrainingRun.lease_owner == owner, TrainingRun.status == "running")
        .values(
            status="queued",
            lease_owner=None,
            lease_expires_at=None,
            attempt=TrainingRun.attempt - 1,
            progress={"stage": "queued", "note": note},
        )
        .execution_options(synchronize_session=False)
    )
    session.commit()
    return bool(result.rowcount == 1)  # type: ignore[attr-defined]


def reap_expired(session: Session, *, max_attempts: int, now: datetime | None = None) -> list[tuple[str, str]]:
    """Re-queue (or fail, after ``max_attempts``) running runs whose lease expired; return (id, new status)."""
    now = now or utcnow()
    stmt = select(TrainingRun).where(TrainingRun.status == "running", TrainingRun.lease_expires_at < now)
    if session.scalars(stmt.with_only_columns(TrainingRun.id).limit(1)).first() is None:
        session.rollback()
        return []  # the usual case, answered by a read without the write lock
    begin_write(session)
    if session.get_bind().dialect.name == "postgresql":
        stmt = stmt.with_for_update(skip_locked=True)
    changed: list[tuple[str, str]] = []
    for run in session.scalars(stmt).all():
        lost = f"lease of worker {run.lease_owner} expired at {run.lease_expires_at.isoformat() if run.lease_expires_at else '?'}"
        if run.attempt >= max_attempts:
            run.status = "failed"
            run.error = f"training worker lost ({lost}) on attempt {run.attempt} of {max_attempts}"
            run.finished_at = now
            run.progress = {**(run.progress or {}), "stage": "failed"}
        else:
            run.status = "queued"
            run.progress = {"stage": "queued", "note": f"re-queued: {lost}"}
        run.lease_owner = None
        run.lease_expires_at = None
        changed.append((run.id, run.status))
        logger.warning("training run %s: %s -> %s", run.id, lost, run.status)
    session.commit()
    return changed


def finish(session: Session, *, run: TrainingRun, result: dict[str, Any], now: datetime | None = None) -> None:
    """Mark a claimed run succeeded with its ``result`` (inside the caller's transaction; no commit)."""
    now = now or utcnow()
    run.status = "succeeded"
    run.finished_at = now
    run.result = result
    run.error = None
    run.lease_owner = None
    run.lease_expires_at = None
    run.progress = {**(run.progress or {}), "stage": "done"}
    session.flush()
