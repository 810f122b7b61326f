"""The operator dashboard: the static page (public) and its aggregate JSON endpoints (admin).

The page at ``/dashboard`` and its assets carry no data and need no token; the page
asks for the admin token, keeps it in sessionStorage and sends it as an
``Authorization: Bearer`` header to the JSON API, so the token never appears in a
URL or an access log. plotly.js is served from the installed ``plotly`` package
(no asset comes from the internet).
"""

from __future__ import annotations

import gzip
import hashlib
from datetime import UTC, datetime, timedelta
from functools import cache
from importlib import resources
from typing import Annotated

from fastapi import APIRouter, Query, Request
from fastapi.responses import HTMLResponse, Response

from service.api.deps import AdminDep, RecordedDecisionsDep, SessionDep, SettingsDep, check_range
from service.api.schemas.common import Timestamp
from service.api.schemas.dashboard import BuildingStatusPublic, OverviewPublic, SeriesPublic
from service.api.schemas.errors import error_responses
from service.dashboard import views
from service.domain import buildings
from service.domain.errors import ErrorDetail, InvalidInputError, NotFoundError

router = APIRouter(tags=["dashboard"])

MAX_SERIES_SPAN = timedelta(days=400)
DEFAULT_SERIES_DAYS = 7.0

# The page only talks to its own origin; plotly sets inline styles, so style-src allows them.
PAGE_HEADERS = {
    "Content-Security-Policy": (
        "default-src 'none'; script-src 'self'; style-src 'self' 'unsafe-inline'; "
        "img-src 'self' data: blob:; font-src 'self' data:; connect-src 'self'; "
        "base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
    ),
    "Referrer-Policy": "no-referrer",
    "X-Content-Type-Options": "nosniff",
    "Cache-Control": "no-cache",
}

# name -> (package, resource path, media type); nothing outside this table is served.
ASSETS: dict[str, tuple[str, str, str]] = {
    "dashboard.js": ("service.dashboard", "static/dashboard.js", "text/javascript; charset=utf-8"),
    "dashboard.css": ("service.dashboard", "static/dashboard.css", "text/css; charset=utf-8"),
    "plotly.min.js": ("plotly", "package_data/plotly.min.js", "text/javascript; charset=utf-8"),
}


@cache
def _asset(name: str) -> tuple[bytes, bytes, str]:
    """Return an asset's bytes, its gzip form and a short content hash (read once per process)."""
    package, path, _ = ASSETS[name]
    data = resources.files(package).joinpath(path).read_bytes()
    return data, gzip.compress(data, compresslevel=6, mtime=0), hashlib.sha256(data).hexdigest()[:12]


@cache
def _page() -> str:
    html = resources.files("service.dashboard").joinpath("static/index.html").read_text("utf-8")
    for name in ASSETS:  # versioned URLs: an asset may be cached for long, a new build changes its URL
        html = html.replace(f"assets/{name}", f"assets/{name}?v={_asset(name)[2]}")
    return html


@router.get("/dashboard", response_class=HTMLResponse, include_in_schema=False)
async def dashboard_page() -> HTMLResponse:
    """Serve the dashboard page (static; it asks for the admin token itself)."""
    return HTMLResponse(_page(), headers=PAGE_HEADERS)


@router.get("/dashboard/assets/{name}", include_in_schema=False)
def dashboard_asset(name: str, request: Request) -> Response:
    """Serve one of the page's assets, gzipped when the client accepts it."""
    if name not in ASSETS:
        raise NotFoundError(f"no dashboard asset {name!r}")
    data, gz, digest = _asset(name)
    headers = {
        "Cache-Control": "public, max-age=86400",
        "ETag": f'"{digest}"',
        "X-Content-Type-Options": "nosniff",
        "Vary": "Accept-Encoding",
    }
    if request.headers.get("if-none-match") == headers["ETag"]:
        return Response(status_code=304, headers=headers)
    if "gzip" in request.headers.get("accept-encoding", ""):
        headers["Content-Encoding"] = "gzip"
        data = gz
    return Response(data, media_type=ASSETS[name][2], headers=headers)


@router.get(
    "/v1/dashboard/buildings",
    response_model=OverviewPublic,
    responses=error_responses(401, 403, 503),
)
def buildings_overview(
    _recorded: RecordedDecisionsDep,
    _admin: AdminDep,
    session: SessionDep,
    settings: SettingsDep,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Annotated[int, Query(ge=0, le=2**31 - 1)] = 0,
) -> OverviewPublic:
    """Retrieve every building's status, champion version, last reading age and last day's decisions."""
    now = datetime.now(UTC)
    rows = views.overview(
        session,
        now=now,
        max_reading_age=timedelta(minutes=settings.decision_max_reading_age_min),
        limit=limit,
        offset=offset,
    )
    return OverviewPublic(generated_at=now, buildings=[BuildingStatusPublic.from_view(r) for r in rows])


@router.get(
    "/v1/dashboard/buildings/{building_id}/series",
    response_model=SeriesPublic,
    responses=error_responses(401, 403, 404, 422, 503),
)
def building_series(
    _recorded: RecordedDecisionsDep,
    building_id: str,
    _admin: AdminDep,
    session: SessionDep,
    start: Annotated[
        Timestamp | None, Query(description="inclusive; default 7 days before end; before end", examples=["2024-06-01T00:00:00Z"])
    ] = None,
    end: Annotated[
        Timestamp | None,
        Query(
            description="exclusive; default just after the latest reading (or 7 days after start); "
            f"after start, at most {MAX_SERIES_SPAN.days} days after it",
            examples=["2024-06-02T00:00:00Z"],
        ),
    ] = None,
    max_points: Annotated[int, Query(ge=10, le=5000, description="most buckets per series")] = 600,
) -> SeriesPublic:
    """Retrieve readings and decisions over a period, downsampled by time to at most ``max_points``."""
    building = buildings.get(session, building_id=building_id)
    if start is None or end is None:
        if end is None:
            end = (
                views.default_period(session, building_id=building.id, days=DEFAULT_SERIES_DAYS)[1]
                if start is None
                else start + timedelta(days=DEFAULT_SERIES_DAYS)
            )
        if start is None:
            start = end - timedelta(days=DEFAULT_SERIES_DAYS)
    start, end = start.astimezone(UTC), end.astimezone(UTC)
    check_range(start, end)
    if end - start > MAX_SERIES_SPAN:
        raise InvalidInputError(
            "range too long",
            [ErrorDetail(field="end", reason=f"at most {MAX_SERIES_SPAN.days} days after start")],
        )
    return SeriesPublic.from_view(
        views.series(session, building=building, start=start, end=end, max_points=max_points)
    )
