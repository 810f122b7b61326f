"""Readings of a building."""

from __future__ import annotations

import logging
from datetime import timedelta
from typing import Annotated

from fastapi import APIRouter, Query
from sqlalchemy.exc import SQLAlchemyError

from service.api.deps import (
    BuildingAccessDep,
    MetricsDep,
    RangeEnd,
    RangeStart,
    ReadingsRowLimitDep,
    SessionDep,
    SettingsDep,
    check_range,
)
from service.api.schemas.errors import error_responses
from service.api.schemas.readings import (
    ReadingBatchCreate,
    ReadingIngestPublic,
    ReadingPublic,
    ReadingsPublic,
    TrainingRunRef,
)
from service.domain import readings, training

logger = logging.getLogger(__name__)

router = APIRouter(prefix="/v1/buildings/{building_id}/readings", tags=["readings"])

MAX_PAGE_ROWS = 10_000


@router.post(
    "", response_model=ReadingIngestPublic, responses=error_responses(401, 403, 404, 413, 422, 429, 503)
)
def post_readings(
    building: BuildingAccessDep,
    _rows: ReadingsRowLimitDep,
    batch: ReadingBatchCreate,
    session: SessionDep,
    settings: SettingsDep,
    metrics: MetricsDep,
) -> ReadingIngestPublic:
    """Ingest a batch of readings: all or nothing, idempotent, any order, late readings welcome."""
    result = readings.ingest(
        session,
        building_id=building.id,
        readings=batch.readings,
        max_future=timedelta(hours=settings.max_future_hours),
        max_past=timedelta(days=settings.max_past_days) if settings.max_past_days else None,
        values_checked=True,  # the schema enforced finiteness and the physical ranges
    )
    for outcome in ("inserted", "updated", "unchanged"):
        metrics.readings_ingested.inc(getattr(result, outcome), result=outcome)
    # After the commit: queue a data-triggered run if this batch completed the span, and report the
    # building's active run (the bridge pauses the simulation while it is queued or running).
    try:
        run = training.data_trigger(session, building_id=building.id, settings=settings)
    except SQLAlchemyError:
        logger.exception("data trigger check of building %s failed; the readings are stored", building.id)
        session.rollback()
        run = None
    return ReadingIngestPublic(
        inserted=result.inserted,
        updated=result.updated,
        unchanged=result.unchanged,
        training_run=None if run is None else TrainingRunRef(id=run.id, status=run.status),
    )


@router.get("", response_model=ReadingsPublic, responses=error_responses(401, 403, 404, 422, 503))
def get_readings(
    building: BuildingAccessDep,
    session: SessionDep,
    start: RangeStart = None,
    end: RangeEnd = None,
    limit: Annotated[int, Query(ge=1, le=MAX_PAGE_ROWS)] = 1000,
) -> ReadingsPublic:
    """Retrieve readings with ``start <= timestamp < end``, ordered by time, one page at a time."""
    check_range(start, end)
    rows = readings.get_all(session, building_id=building.id, start=start, end=end, limit=limit)
    page = [
        ReadingPublic(
            timestamp=r.ts,
            zone_temp_c=r.zone_temp_c,
            outdoor_temp_c=r.outdoor_temp_c,
            solar_w_m2=r.solar_w_m2,
            occupancy=r.occupancy,
            hvac_power_w=r.hvac_power_w,
            supply_airflow_m3s=r.supply_airflow_m3s,
        )
        for r in rows
    ]
    next_start = rows[-1].ts + readings.STEP if len(rows) == limit else None
    return ReadingsPublic(readings=page, next_start=next_start)
