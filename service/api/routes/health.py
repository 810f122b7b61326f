"""Liveness, readiness and metrics."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, PlainTextResponse
from sqlalchemy import text

from service.api.deps import MetricsDep
from service.api.errors import DATABASE_UNAVAILABLE, error_response
from service.api.schemas.errors import error_responses
from service.storage import migrate

router = APIRouter(tags=["operations"])

PROMETHEUS_CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"


@router.get("/healthz", summary="Liveness")
async def healthz() -> dict[str, str]:
    """Answer while the process is alive (does not touch the database)."""
    return {"status": "ok"}


@router.get("/readyz", summary="Readiness", responses=error_responses(503))
def readyz(request: Request) -> JSONResponse:
    """Answer 200 when the database answers and is migrated to head, else 503."""
    head = request.app.state.head_revision
    try:
        with request.app.state.engine.connect() as connection:
            connection.execute(text("SELECT 1"))
            current = migrate.current_revision(connection)
    except DATABASE_UNAVAILABLE:
        return error_response(503, "database_unavailable", "the database does not answer")
    if current != head:
        return error_response(
            503, "not_migrated", f"database at revision {current}, code expects {head}: run 'modnn migrate'"
        )
    return JSONResponse({"status": "ready", "revision": current})


@router.get("/metrics", summary="Prometheus metrics", response_class=PlainTextResponse)
def metrics(metrics: MetricsDep) -> PlainTextResponse:
    """Return the metrics in the Prometheus text format."""
    return PlainTextResponse(metrics.render(), media_type=PROMETHEUS_CONTENT_TYPE)
