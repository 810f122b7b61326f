"""Decisions: the 15-minute airflow/setpoint a building applies, and the record of them."""

from __future__ import annotations

import logging
from datetime import timedelta
from typing import Annotated

from fastapi import APIRouter, Query, Request

from service.api.deps import BuildingAccessDep, MetricsDep, SessionDep, SettingsDep
from service.api.errors import is_database_unavailable
from service.api.schemas.common import Timestamp
from service.api.schemas.decisions import (
    DecisionPublic,
    DecisionsPublic,
    PlanStepPublic,
    StoredDecisionPublic,
)
from service.api.schemas.errors import error_responses
from service.domain import decisions
from service.domain.errors import ErrorDetail, InvalidInputError

logger = logging.getLogger(__name__)

router = APIRouter(prefix="/v1/buildings/{building_id}", tags=["decisions"])

MAX_PAGE_ROWS = 10_000


@router.get("/decision", response_model=DecisionPublic, responses=error_responses(401, 403, 404, 422, 503))
def get_decision(
    request: Request,
    building: BuildingAccessDep,
    at: Annotated[Timestamp, Query(description="start of the interval to control, on the 15-minute grid")],
    session: SessionDep,
    settings: SettingsDep,
    metrics: MetricsDep,
) -> DecisionPublic:
    """Decide the interval starting at ``at``: the champion's control law, else the on-off fallback."""
    at_utc = decisions.check_decision_time(at)
    result = decisions.decide(
        session,
        building=building,
        at=at_utc,
        cache=request.app.state.champions,
        typical_days=request.app.state.typical_days,
        max_reading_age=timedelta(minutes=settings.decision_max_reading_age_min),
        budget_s=settings.decision_budget_ms / 1000.0,
    )
    try:
        decisions.record(session, decision=result)
    except Exception as exc:
        if not is_database_unavailable(exc):
            raise
        # The database reads but does not take writes (read-only, disk full, unwritable file): the
        # building still gets its decision; only the record of it is lost (docs/reliability.md).
        session.rollback()
        logger.warning("decision for building %s at %s served but not recorded: %s", building.id, at_utc, exc)
    metrics.decisions.inc(source=result.source)
    return DecisionPublic(
        building_id=result.building_id,
        timestamp=result.timestamp,
        valid_until=result.valid_until,
        supply_airflow_m3s=result.supply_airflow_m3s,
        setpoint_c=result.setpoint_c,
        hvac_power_w=result.hvac_power_w,
        source=result.source,  # type: ignore[arg-type]
        model_version=result.model_version,
        reason=result.reason,
        plan=[PlanStepPublic(**vars(step)) for step in result.plan],
    )


@router.get("/decisions", response_model=DecisionsPublic, responses=error_responses(401, 403, 404, 422, 503))
def get_decisions(
    building: BuildingAccessDep,
    session: SessionDep,
    start: Annotated[Timestamp | None, Query(description="inclusive")] = None,
    end: Annotated[Timestamp | None, Query(description="exclusive")] = None,
    limit: Annotated[int, Query(ge=1, le=MAX_PAGE_ROWS)] = 1000,
) -> DecisionsPublic:
    """Retrieve the decisions served with ``start <= timestamp < end``, ordered by time."""
    if start is not None and end is not None and start >= end:
        raise InvalidInputError("start must be before end", [ErrorDetail(field="start", reason="must be before end")])
    rows = decisions.get_all(session, building_id=building.id, start=start, end=end, limit=limit)
    page = [
        StoredDecisionPublic(
            timestamp=r.ts,
            served_at=r.served_at,
            source=r.source,  # type: ignore[arg-type]
            model_version=r.model_version,
            supply_airflow_m3s=r.supply_airflow_m3s,
            setpoint_c=r.setpoint_c,
            hvac_power_w=r.hvac_power_w,
            reason=r.reason,
        )
        for r in rows
    ]
    next_start = rows[-1].ts + decisions.STEP if len(rows) == limit else None
    return DecisionsPublic(decisions=page, next_start=next_start)
