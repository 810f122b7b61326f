"""Weather forecasts of a building."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from service.api.deps import (
    BuildingAccessDep,
    ForecastRowLimitDep,
    MetricsDep,
    SessionDep,
    SettingsDep,
    check_range,
)
from service.api.schemas.common import Timestamp
from service.api.schemas.errors import error_responses
from service.api.schemas.forecasts import (
    ForecastCreate,
    ForecastIngestPublic,
    ForecastPointPublic,
    ForecastPublic,
)
from service.domain import forecasts
from service.domain.errors import ErrorDetail, InvalidInputError

router = APIRouter(prefix="/v1/buildings/{building_id}/forecasts", tags=["forecasts"])


@router.post(
    "", response_model=ForecastIngestPublic, responses=error_responses(401, 403, 404, 413, 422, 429, 503)
)
def post_forecast(
    building: BuildingAccessDep,
    _rows: ForecastRowLimitDep,
    body: ForecastCreate,
    session: SessionDep,
    metrics: MetricsDep,
    settings: SettingsDep,
) -> ForecastIngestPublic:
    """Store a forecast issue; for each timestamp the latest ``issued_at`` wins."""
    result = forecasts.ingest(
        session, building_id=building.id, issued_at=body.issued_at, points=body.points, values_checked=True,
        keep_days=settings.forecast_keep_days,
    )
    for outcome in ("inserted", "updated", "unchanged"):
        metrics.forecast_points_ingested.inc(getattr(result, outcome), result=outcome)
    return ForecastIngestPublic(inserted=result.inserted, updated=result.updated, unchanged=result.unchanged)


@router.get("", response_model=ForecastPublic, responses=error_responses(401, 403, 404, 422, 503))
def get_forecast(
    building: BuildingAccessDep,
    session: SessionDep,
    start: Annotated[Timestamp, Query(description="inclusive; before end", examples=["2024-06-01T00:00:00Z"])],
    end: Annotated[
        Timestamp,
        Query(description=f"exclusive; after start, at most {forecasts.MAX_RANGE.days} days after it", examples=["2024-06-02T00:00:00Z"]),
    ],
    as_of: Annotated[
        Timestamp | None, Query(description="only issues issued at or before this time", examples=["2024-06-02T00:00:00Z"])
    ] = None,
) -> ForecastPublic:
    """Retrieve the winning forecast point per timestamp over ``start <= timestamp < end``."""
    check_range(start, end)
    if end - start > forecasts.MAX_RANGE:
        raise InvalidInputError(
            "range too long", [ErrorDetail(field="end", reason=f"at most {forecasts.MAX_RANGE} after start")]
        )
    points = forecasts.get_forecast(session, building_id=building.id, start=start, end=end, as_of=as_of)
    return ForecastPublic(
        points=[
            ForecastPointPublic(
                timestamp=p.ts,
                outdoor_temp_c=p.outdoor_temp_c,
                solar_w_m2=p.solar_w_m2,
                issued_at=p.issued_at,
            )
            for p in points
        ]
    )
