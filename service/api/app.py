"""The app factory: ``create_app(settings) -> FastAPI``."""

from __future__ import annotations

import asyncio
import logging
import threading
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI
from fastapi.middleware.cors import CORSMiddleware
from sqlalchemy import Engine

from service import __version__
from service.api import fastpath
from service.api.errors import install_error_handlers, is_database_unavailable
from service.api.middleware import (
    BodySizeLimitMiddleware,
    RateLimitMiddleware,
    RequestMetricsMiddleware,
    TokenBucketLimiter,
)
from service.api.openapi import install_openapi
from service.api.routes import buildings, dashboard, decisions, forecasts, health, models, readings, training
from service.config import Settings
from service.domain import decisions as decisions_domain
from service.domain.metrics import Metrics
from service.domain.model_views import ModelCache
from service.domain.recorder import DecisionRecorder
from service.storage import migrate
from service.storage.db import SqliteCheckpointer, make_engine, make_sessionmaker

logger = logging.getLogger(__name__)

OPENAPI_TAGS = [
    {
        "name": "buildings",
        "description": "Buildings, their comfort band, HVAC limits and peak window (admin creates).",
    },
    {
        "name": "readings",
        "description": "15-minute sensor readings; a reading describes the interval ENDING at its timestamp.",
    },
    {"name": "forecasts", "description": "Weather forecast issues; the latest issue wins per timestamp."},
    {
        "name": "decisions",
        "description": "15-minute airflow/setpoint decisions (control law or on-off fallback) and their record.",
    },
    {
        "name": "training",
        "description": "Training runs: queued, claimed by one worker, progress, outcome (admin; the gateway may poll its own).",
    },
    {
        "name": "models",
        "description": "The model registry: versions, gate reports, dashboard views, promotion, rollback, audit log (admin).",
    },
    {"name": "operations", "description": "Liveness, readiness and Prometheus metrics."},
]

DESCRIPTION = """\
Learns a physics-consistent ModNN model of each building, gates it, and serves
15-minute decisions. Auth: `Authorization: Bearer <token>` (the admin token, or a
building's gateway token). Every error body is
`{"error": {"code": "<snake_case>", "message": "...", "details": [{"row", "field", "reason"}]}}`.
"""


def create_app(settings: Settings, *, engine: Engine | None = None) -> FastAPI:
    """Build the API for these settings (an engine may be passed in; otherwise one is made and owned)."""
    owns_engine = engine is None
    engine = engine or make_engine(settings.database_url)
    # SQLite's WAL checkpoints in a thread of their own, not in the commit of a request (storage.db).
    checkpointer = (SqliteCheckpointer(engine, settings.sqlite_checkpoint_s)
                    if SqliteCheckpointer.applies(engine, settings.sqlite_checkpoint_s) else None)

    @asynccontextmanager
    async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
        scheduler = None
        if settings.scheduler_in_process:
            # The retraining triggers and a training worker in this process (the SQLite default);
            # imported here so an app without it never loads APScheduler.
            from service.domain.scheduler import Scheduler

            scheduler = Scheduler(settings, app.state.sessionmaker)
            scheduler.start()
        app.state.scheduler = scheduler
        refresher = decisions_domain.ChampionRefresher(
            lambda: app.state.champions, app.state.sessionmaker, settings.champion_refresh_s)
        refresher.start()
        if checkpointer is not None:
            checkpointer.start()
        if settings.serving_warm_up:
            threading.Thread(target=decisions_domain.warm_up_serving, name="modnn-warm-up", daemon=True).start()
        try:
            yield
        finally:
            refresher.stop()
            if checkpointer is not None:
                await asyncio.to_thread(checkpointer.stop)
            if scheduler is not None:
                await asyncio.to_thread(scheduler.shutdown)  # a run in progress goes back to the queue
            await asyncio.to_thread(app.state.recorder.close)  # the decisions served, recorded
            if owns_engine:
                engine.dispose()

    app = FastAPI(
        title="ModNN building-control service",
        version=__version__,
        description=DESCRIPTION,
        openapi_tags=OPENAPI_TAGS,
        lifespan=lifespan,
    )
    metrics = Metrics()
    app.state.settings = settings
    app.state.engine = engine
    app.state.sessionmaker = make_sessionmaker(engine)
    app.state.metrics = metrics
    app.state.head_revision = migrate.head_revision()
    # loaded control laws, by model version; MODNN_CHAMPION_CACHE_SIZE of them
    app.state.champions = decisions_domain.make_champion_cache(app.state.sessionmaker, max_entries=settings.champion_cache_size)
    app.state.typical_days = decisions_domain.TypicalDayCache()
    app.state.gateways = decisions_domain.GatewayBuildings()  # gateway tokens' building rows (checked per use)
    # served decisions' records, written behind the answers in batches (service.domain.recorder)
    app.state.recorder = DecisionRecorder(
        app.state.sessionmaker,
        is_unavailable=is_database_unavailable,
        max_delay_s=settings.decision_record_delay_ms / 1000.0,
    )
    app.state.deciding = threading.BoundedSemaphore(settings.decision_concurrency)  # decisions at once
    app.state.model_cache = ModelCache()  # dashboard views: loaded model versions, by (building, version)

    install_error_handlers(app)
    app.add_middleware(BodySizeLimitMiddleware, max_body_bytes=settings.max_body_bytes)
    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_origins,
            allow_methods=["GET", "POST", "PUT", "PATCH", "DELETE"],
            allow_headers=["Authorization", "Content-Type"],
        )
    if settings.rate_limit_per_s > 0:  # before auth and the body: a limited request costs nothing
        limiter = TokenBucketLimiter(rate_per_s=settings.rate_limit_per_s, burst=settings.rate_limit_burst)
        app.add_middleware(RateLimitMiddleware, limiter=limiter)
    app.add_middleware(RequestMetricsMiddleware, metrics=metrics)  # outermost: sees every answer

    app.include_router(health.router)
    app.include_router(buildings.router)
    app.include_router(readings.router)
    app.include_router(forecasts.router)
    app.router.routes.insert(0, decisions.fast_decision_route)  # serves GET .../decision (see there)
    app.router.routes.insert(0, decisions.fast_post_decision_route)  # serves a gateway's POST .../decision
    app.include_router(decisions.router)
    app.include_router(training.router)
    app.include_router(models.router)
    app.include_router(dashboard.router)
    fastpath.install(app)  # serves the readings and forecast POSTs a gateway makes (see there)
    install_openapi(app, settings)  # the settings' limits and the links between operations
    return app
