"""Liveness, readiness and metrics."""

from __future__ import annotations

import os
from pathlib import Path

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, PlainTextResponse
from sqlalchemy import Connection, text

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
    """Answer 200 when the database answers, takes writes and is migrated to head, else 503."""
    head = request.app.state.head_revision
    engine = request.app.state.engine
    try:
        with engine.connect() as connection:
            connection.execute(text("SELECT 1"))
            current = migrate.current_revision(connection)
            read_only = _read_only(connection)
    except DATABASE_UNAVAILABLE:
        return error_response(503, "database_unavailable", "the database does not answer")
    if current != head:
        return error_response(
            503, "not_migrated", f"database at revision {current}, code expects {head}: run 'modnn migrate'"
        )
    if read_only:
        return error_response(
            503, "database_read_only", f"the database answers but cannot be written: {read_only}"
        )
    return JSONResponse({"status": "ready", "revision": current})


def _read_only(connection: Connection) -> str | None:
    """Return why the database cannot take writes, or None (no write is made to find out)."""
    if connection.dialect.name == "postgresql":
        # A standby after a failover, or default_transaction_read_only: reads work, every write fails.
        if connection.execute(text("SHOW transaction_read_only")).scalar() == "on":
            return "transactions are read-only (a standby, or default_transaction_read_only)"
        return None
    database = connection.engine.url.database
    if connection.dialect.name != "sqlite" or not database or database == ":memory:":
        return None
    # os.access sees modes, read-only mounts and immutable files (which even root cannot write).
    path = Path(database)
    for p in (path, Path(f"{path}-wal"), Path(f"{path}-shm"), path.parent):
        if p.exists() and not os.access(p, os.W_OK):
            return f"{p.name if p != path.parent else 'its directory'} is not writable"
    return None


@router.get("/metrics", summary="Prometheus metrics", response_class=PlainTextResponse)
def metrics(metrics: MetricsDep) -> PlainTextResponse:
    """Return the metrics in the Prometheus text format."""
    return PlainTextResponse(metrics.render(), media_type=PROMETHEUS_CONTENT_TYPE)
