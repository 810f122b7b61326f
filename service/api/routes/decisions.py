"""Decisions: the 15-minute airflow/setpoint a building applies, and the record of them."""

from __future__ import annotations

import asyncio
import concurrent.futures
import datetime as dt
import functools
import logging
import threading
from collections.abc import Callable, Sequence
from datetime import timedelta
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Path, Query, Request, Response
from fastapi.exceptions import RequestValidationError
from fastapi.security import HTTPAuthorizationCredentials
from pydantic import TypeAdapter, ValidationError
from pydantic_core import to_json
from sqlalchemy.orm import Session
from starlette.routing import Match, Route
from starlette.types import Scope

from service.api.deps import (
    BuildingAccessDep,
    RangeEnd,
    RangeStart,
    ReadingsRowLimitDep,
    RecordedDecisionsDep,
    SessionDep,
    authorize_building,
    bearer_scheme,
    check_range,
)
from service.api.fastpath import FastPostRoute, ingest_readings, parse_body
from service.api.schemas.common import GRID_RULE, GRID_TIMESTAMP_PATTERN, Timestamp
from service.api.schemas.decisions import (
    DecisionIngestPublic,
    DecisionPublic,
    DecisionRequest,
    DecisionsPublic,
    StoredDecisionPublic,
)
from service.api.schemas.errors import error_responses
from service.config import Settings
from service.domain import decisions
from service.domain.errors import AuthenticationRequiredError, InvalidInputError
from service.domain.metrics import Metrics
from service.domain.recorder import DecisionRecorder
from service.domain.security import hash_token, is_admin_token

logger = logging.getLogger(__name__)

router = APIRouter(prefix="/v1/buildings/{building_id}", tags=["decisions"])

MAX_PAGE_ROWS = 10_000

# Run in the decisions' thread before the decision (the decision POST's readings): (``at``, the JSON
# members its answer adds to the decision's body), or None: not served here (the documented route answers).
Prepare = Callable[[], tuple[str, bytes] | None]


async def fast_get_decision(request: Request) -> Response:
    """What serves ``GET /decision``: :func:`get_decision` without FastAPI's request handling.

    The route is asked by every building every 15 minutes and answered in a few ms, of which FastAPI's
    parameter and dependency handling would be a tenth. This plain Starlette route (``fast_decision_route``),
    registered in front of the documented one, reads the same parameters the same way (the bearer
    token as HTTPBearer parses it, ``at`` required, a missing one the same 422), takes GET only, and
    answers through the same :func:`answer_decision`; tests/decisions/test_decision_route.py checks
    both give the same answers.
    """
    at = request.query_params.get("at")
    if at is None:
        raise RequestValidationError([{"type": "missing", "loc": ("query", "at"), "msg": "Field required", "input": None}])
    scheme, _, token = (request.headers.get("authorization") or "").partition(" ")
    return await answer_decision(
        request, building_id=request.path_params["building_id"], token=token if scheme.lower() == "bearer" else "", at=at
    )


class _PlainRoute(Route):
    """A Starlette route that names itself in ``scope["route"]``, as FastAPI's own routes do: the
    request metrics label requests by its path template (FastAPI's router sets it only for its routes)."""

    def matches(self, scope: Scope) -> tuple[Match, Scope]:
        match, child_scope = super().matches(scope)
        if match is not Match.NONE:
            child_scope["route"] = self
        return match, child_scope


# Registered by the app in front of every other route (service.api.app; an included router would
# rebuild it as a plain Route).
fast_decision_route = _PlainRoute(
    router.prefix + "/decision", fast_get_decision, methods=["GET"], include_in_schema=False, name="decision"
)
fast_decision_route.methods.discard("HEAD")  # Starlette adds HEAD to a GET route; FastAPI's does not


async def fast_post_decision(request: Request, token: str, building_id: str, body: bytes) -> Response | None:
    """What serves ``POST /decision`` for a gateway token and a JSON body (service.api.fastpath's
    ``FastPostRoute``): :func:`post_decision` without FastAPI's request handling, in ONE call of the
    decisions' executor (parse, authorise, ingest, decide). A body the schema refuses, or that may hold
    more rows than ``MODNN_MAX_BATCH_ROWS``, goes to the documented route (None); tests/decisions/
    test_decision_post.py checks both give the same answers."""
    state = request.app.state

    def prepare() -> tuple[str, bytes] | None:
        asked = parse_body(DecisionRequest, body, state.settings.max_batch_rows)
        return None if asked is None else _ingest(state, token=token, building_id=building_id, asked=asked)

    return await answer_decision(request, building_id=building_id, token=token, prepare=prepare)


# Registered by the app in front of every other route, as fast_decision_route.
fast_post_decision_route = FastPostRoute(router.prefix + "/decision", name="post_decision_fast",
                                         answer=fast_post_decision)


def _ingest(state: Any, *, token: str, building_id: str, asked: DecisionRequest) -> tuple[str, bytes]:
    """The decision POST's readings, ingested as ``POST .../readings`` does (after ``at`` is checked:
    a refused request writes nothing); returns ``at`` and the answer's ``readings`` and ``training_run``."""
    answer = ingest_readings(state, token=token, building_id=building_id, rows=asked.readings,
                             check=lambda: decisions.check_decision_time(asked.at))
    run = answer.pop("training_run")
    return asked.at.isoformat(), b'"readings":' + to_json(answer) + b',"training_run":' + to_json(run)


@router.get(
    "/decision",
    response_model=DecisionPublic,  # documents the body in OpenAPI; the route builds the JSON itself
    responses=error_responses(401, 403, 404, 422, 503),
)
async def get_decision(
    request: Request,
    building_id: Annotated[str, Path(description="Building id (uuid)")],
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer_scheme)],
    at: Annotated[
        str,
        Query(
            description=f"start of the interval to control: ISO 8601 with a UTC offset, {GRID_RULE}",
            examples=["2024-06-01T15:00:00-07:00"],
            json_schema_extra={"format": "date-time", "pattern": GRID_TIMESTAMP_PATTERN},
        ),
    ],
) -> Response:
    """Decide the interval starting at ``at``: the champion's control law, else the on-off fallback."""
    # The documented signature; requests are served by fast_get_decision, in front of this route.
    token = credentials.credentials if credentials is not None else ""
    return await answer_decision(request, building_id=building_id, token=token, at=at)


@router.post(
    "/decision",
    response_model=DecisionIngestPublic,  # documents the body in OpenAPI; the route builds the JSON itself
    responses=error_responses(401, 403, 404, 413, 422, 429, 503),
)
async def post_decision(
    request: Request,
    building: BuildingAccessDep,
    _rows: ReadingsRowLimitDep,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer_scheme)],
    asked: DecisionRequest,
) -> Response:
    """Ingest the readings, then decide the interval starting at ``at``: one request per interval.

    First ``readings`` exactly as ``POST .../readings`` (the same validation, idempotency, errors in the
    same order and data trigger; committed), then the decision exactly as ``GET .../decision?at=`` (the
    same body, fallbacks, budget and record: the budget starts once the readings are stored). The
    answer is the GET's body plus ``readings`` (the counts) and ``training_run`` (as POST .../readings
    reports it). Refused readings (4xx) write nothing and make no decision; a 503 is the readings'
    (retrying the same request is safe).
    """
    # Gateways' requests are served by fast_post_decision, in front of this route.
    token = credentials.credentials if credentials is not None else ""
    state = request.app.state
    answer = await answer_decision(request, building_id=building.id, token=token,
                                   prepare=lambda: _ingest(state, token=token, building_id=building.id, asked=asked))
    assert answer is not None  # prepare always serves
    return answer


async def answer_decision(request: Request, *, building_id: str, token: str, at: str = "",
                          prepare: Prepare | None = None) -> Response | None:
    """The decision's answer: authorise, decide, answer within the budget; the record behind it.

    ``prepare`` (the decision POST): run first in the same thread; it gives ``at`` and the members
    added to the body, or None (this returns None: not served here). The budget starts when it is done.
    """
    # ONE thread-pool call: authorisation, then ``at`` (so 401/403/404 come before a 422 for it, as on
    # the other building routes, which validate in a dependency), the reads, the control law and the
    # JSON; the record is written behind the answer (DecisionRecorder). The loop holds the budget
    # (decisions.DecisionRace): past it, the fallback the thread offered is the answer, and the one
    # recorded.
    if not token:  # no database needed for a 401
        raise AuthenticationRequiredError("missing bearer token: send 'Authorization: Bearer <token>'")
    state = request.app.state
    settings: Settings = state.settings
    race = decisions.DecisionRace()
    decide = functools.partial(
        serve_decision, state.sessionmaker, token=token, building_id=building_id,
        champions=state.champions, typical_days=state.typical_days, settings=settings, metrics=state.metrics,
        race=race, deciding=state.deciding, gateways=state.gateways, recorder=state.recorder,
    )
    loop = asyncio.get_running_loop()
    members = b""
    if prepare is None:
        task = loop.run_in_executor(_deciders(), functools.partial(decide, at=at))
    else:
        prepared: asyncio.Future[bytes] = loop.create_future()
        task = loop.run_in_executor(_deciders(), _prepare_then_decide, prepare, decide, loop, prepared)
        # The readings' write has no budget (as the decision's reads): the decision's starts after it.
        await asyncio.wait({task, prepared}, return_when=asyncio.FIRST_COMPLETED)
        if not prepared.done() and await task is None:  # (awaiting raises what the thread raised)
            return None
        members = prepared.result()
    done, _ = await asyncio.wait({task}, timeout=settings.decision_budget_ms / 1000.0)
    if not done:
        fallback = race.expire()
        if fallback is not None:
            task.add_done_callback(_log_late_failure)
            return Response(_with_members(decision_json(fallback), members), media_type="application/json")
    # Answered in time, or still before the model (reading the database has no budget: a 503 if it fails).
    body = await task
    assert body is not None
    return Response(_with_members(body, members), media_type="application/json")


def _prepare_then_decide(prepare: Prepare, decide: Callable[..., bytes], loop: asyncio.AbstractEventLoop,
                         prepared: asyncio.Future[bytes]) -> bytes | None:
    """The decision POST's thread: ``prepare`` (the readings), tell the loop (its budget starts), decide."""
    ready = prepare()
    if ready is None:
        return None
    at, members = ready
    loop.call_soon_threadsafe(lambda: prepared.done() or prepared.set_result(members))
    return decide(at=at)


def _with_members(body: bytes, members: bytes) -> bytes:
    """A JSON object's bytes with ``members`` (``"key":value,...``) added at its end."""
    return body[:-1] + b"," + members + b"}" if members else body


_DECIDERS: concurrent.futures.ThreadPoolExecutor | None = None
_DECIDERS_LOCK = threading.Lock()


def _deciders() -> concurrent.futures.ThreadPoolExecutor:
    """The decisions' own threads: a hand-over through asyncio's executor is cheaper than
    anyio's thread pool (no capacity limiter or cancel scopes), and decisions do not queue behind
    the other routes' work. As many threads as anyio's default pool; MODNN_DECISION_CONCURRENCY bounds
    how many decide at once (serve_decision)."""
    global _DECIDERS
    with _DECIDERS_LOCK:
        if _DECIDERS is None:
            _DECIDERS = concurrent.futures.ThreadPoolExecutor(max_workers=40, thread_name_prefix="modnn-decide")
        return _DECIDERS


def _log_late_failure(task: asyncio.Future[bytes]) -> None:
    """A decision answered by the loop's fallback went on in its thread: log what it raised, if anything."""
    if not task.cancelled() and task.exception() is not None:
        logger.warning("decision thread failed after the budget's fallback was served: %r", task.exception())


_TIMESTAMP = TypeAdapter(Timestamp)


def parse_at(at: str) -> dt.datetime:
    """``at`` validated as the Timestamp query parameter FastAPI would validate: the same 422 body."""
    try:
        return _TIMESTAMP.validate_python(at)
    except ValidationError as exc:
        raise RequestValidationError(
            [{**e, "loc": ("query", "at", *e["loc"])} for e in exc.errors(include_url=False)]
        ) from None


def serve_decision(
    sessionmaker: Callable[[], Session],
    *,
    token: str,
    building_id: str,
    at: str,
    champions: decisions.ChampionCache,
    typical_days: decisions.TypicalDayCache,
    settings: Settings,
    metrics: Metrics,
    race: decisions.DecisionRace,
    deciding: threading.BoundedSemaphore,
    gateways: decisions.GatewayBuildings,
    recorder: DecisionRecorder,
) -> bytes:
    """Authorise, decide, count one decision and queue its record; return its JSON body.

    What is recorded and counted is what was served: this thread's decision, or the fallback the
    route answered with when the budget ran out (``race.finish``).
    """
    # At most MODNN_DECISION_CONCURRENCY decisions at once (the rest wait here, in arrival order): a
    # decision is CPU work under the GIL (its numba kernel and SQLite release it), and sixteen at once
    # in sixteen threads all finish late, some past the budget (docs/benchmarks.md "Measurements behind
    # the design"). One queued past its budget gets
    # its fallback as soon as it has read the latest reading (DecisionRace).
    with deciding, sessionmaker() as session:
        decisions.begin_decision(session)
        admin_tokens = settings.admin_tokens
        token_hash: str | None = hash_token(token)
        # A gateway token seen before: its building row from the cache (GatewayBuildings), checked in
        # the decision's read; else authorised through the database (and cached).
        building = gateways.get(token_hash)  # type: ignore[arg-type]
        cached = building is not None and building.id == building_id
        if not cached:
            building, token_hash = _authorize(session, gateways, token=token, admin_tokens=admin_tokens,
                                              building_id=building_id)
        try:
            at_utc = decisions.check_decision_time(parse_at(at))
        except (RequestValidationError, InvalidInputError):
            if cached:  # 401 / 403 / 404 come before a 422: a token no longer valid answers 401
                _authorize(session, gateways, token=token, admin_tokens=admin_tokens, building_id=building_id)
            raise

        def decide(building: Any, token_hash: str | None) -> decisions.DecisionResult:
            return decisions.decide(
                session,
                building=building,
                at=at_utc,
                cache=champions,
                typical_days=typical_days,
                max_reading_age=timedelta(minutes=settings.decision_max_reading_age_min),
                budget_s=settings.decision_budget_ms / 1000.0,
                race=race,
                token_hash=token_hash,
            )

        try:
            result = decide(building, token_hash)
        except decisions.TokenRevokedError:
            gateways.drop(token_hash)  # type: ignore[arg-type]
            building, token_hash = _authorize(session, gateways, token=token, admin_tokens=admin_tokens,
                                              building_id=building_id)  # 401 now, unless valid again
            result = decide(building, token_hash)
        result = race.finish(result)
    recorder.submit(result)  # written behind the answer (service.domain.recorder)
    metrics.decisions.inc(source=result.source)
    return decision_json(result)


def _authorize(
    session: Session, gateways: decisions.GatewayBuildings, *, token: str, admin_tokens: Sequence[str], building_id: str
) -> tuple[Any, str | None]:
    """Authorise through the database (401 / 403 / 404 as every building route); a gateway's building
    row goes to the cache. Returns (building, the token's hash if a gateway token, else None)."""
    building = authorize_building(session, token=token, admin_tokens=admin_tokens, building_id=building_id, plain=True)
    if is_admin_token(token, admin_tokens):
        return building, None
    token_hash = hash_token(token)
    gateways.put(token_hash, building)
    return building, token_hash


def decision_json(result: decisions.DecisionResult) -> bytes:
    """The ``DecisionPublic`` JSON of a decision, without building and validating the pydantic model.

    The same bytes as ``DecisionPublic(...).model_dump_json()`` (pydantic's serializer: datetimes as
    ``...Z``, a non-finite float as null; tests/decisions/test_decision_api.py compares them): built
    without the model build, validation and FastAPI's response serialisation, a share of a decision's time.
    """
    return to_json(
        {
            "building_id": result.building_id,
            "timestamp": result.timestamp,
            "valid_until": result.valid_until,
            "supply_airflow_m3s": float(result.supply_airflow_m3s),
            "setpoint_c": float(result.setpoint_c),
            "hvac_power_w": float(result.hvac_power_w),
            "source": result.source,
            "model_version": None if result.model_version is None else int(result.model_version),
            "reason": result.reason,
            "plan": [
                {
                    "timestamp": step.timestamp,
                    "supply_airflow_m3s": float(step.supply_airflow_m3s),
                    "hvac_power_w": float(step.hvac_power_w),
                    "predicted_zone_temp_c": (
                        None if step.predicted_zone_temp_c is None else float(step.predicted_zone_temp_c)
                    ),
                }
                for step in result.plan
            ],
        },
        inf_nan_mode="null",
    )


@router.get("/decisions", response_model=DecisionsPublic, responses=error_responses(401, 403, 404, 422, 503))
def get_decisions(
    _recorded: RecordedDecisionsDep,
    building: BuildingAccessDep,
    session: SessionDep,
    start: RangeStart = None,
    end: RangeEnd = None,
    limit: Annotated[int, Query(ge=1, le=MAX_PAGE_ROWS)] = 1000,
) -> DecisionsPublic:
    """Retrieve the decisions served with ``start <= timestamp < end``, ordered by time."""
    check_range(start, end)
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
