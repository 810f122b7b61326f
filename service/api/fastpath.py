"""The ingestion POSTs' fast path: what a gateway sends every 15 minutes (a reading) and every hour (a
forecast), served without FastAPI's request handling, every answer the documented route's.

A :class:`FastPostRoute` sits in front of the documented FastAPI route of the same path (``POST
/v1/buildings/{building_id}/readings``, ``.../forecasts``; :func:`install`). It serves the request it
can serve in ONE thread-pool call: a gateway's bearer token, a JSON body that the route's schema
accepts (``model_validate_json``: the same model FastAPI builds from the parsed body) and that cannot
hold more rows than ``MODNN_MAX_BATCH_ROWS``. Every other request (no token, the admin's, another
content type, a body the schema refuses, a batch that may be too large) goes to the documented route,
its body replayed, and is answered there exactly as before: the same 4xx bodies, in the same order
(malformed JSON, then 401 / 403 / 404, then 413, then the schema's 422). What the fast path answers
itself is what that route would answer for the same request: 401 / 403 for a token the database does
not grant, the domain's 422 (after checking the token, so a revoked one answers 401 first), 503 for
a database away (the same messages: the route template is the same), and the same 200 body.

Authorisation of a gateway token seen before costs no statement of its own: its building row comes
from the decision route's cache (``decisions.GatewayBuildings``, by the token's hash), and the write
checks in its own transaction that the hash is still the building's (``buildings.token_is_current``);
a rotated token writes nothing and is refused on its next request, as without the cache.
tests/service/test_fast_ingest.py holds the two routes to the same answers.
"""

from __future__ import annotations

import logging
from collections.abc import Awaitable, Callable, Sequence
from datetime import timedelta
from typing import Any

from fastapi import FastAPI
from fastapi.security.utils import get_authorization_scheme_param
from pydantic import BaseModel, ValidationError
from pydantic_core import to_json
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import State
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import Request
from starlette.responses import Response
from starlette.routing import Match, Route
from starlette.types import Message, Receive, Scope, Send

from service.api.deps import authorize_building
from service.api.routes.forecasts import router as forecasts_router
from service.api.routes.readings import router as readings_router
from service.api.schemas.forecasts import ForecastCreate
from service.api.schemas.readings import FastReadingBatchCreate
from service.domain import buildings, forecasts, readings, training
from service.domain.errors import InvalidInputError
from service.domain.security import hash_token, is_admin_token

logger = logging.getLogger(__name__)

# (app state, bearer token, path building id, body) -> the 200 body, or None: the documented route answers.
Serve = Callable[[State, str, str, bytes], bytes | None]
# The same as a coroutine that makes its own thread-pool call (the decision POST's, in the decisions'
# executor): (request, bearer token, path building id, body) -> the response, or None.
Answer = Callable[[Request, str, str, bytes], Awaitable[Response | None]]


# Set on a request the fast route hands over: the router, entered again, passes it to the next route.
_HANDED_OVER = "modnn.fast_post_handed_over"


class FastPostRoute(Route):
    """``POST <path>`` served by ``serve`` when it can, else by the documented route (module docstring).

    It names itself in ``scope["route"]`` as FastAPI's routes do (the request metrics and the 503
    messages go by its path template, the documented route's). A request it does not serve goes back
    to the app's router, which this route then does not match: the documented route answers it; so
    does a request of another method (its 405 and ``Allow`` are the documented routes').
    """

    def __init__(self, path: str, serve: Serve | None = None, *, name: str, answer: Answer | None = None) -> None:
        super().__init__(path, _FastPostApp(self), methods=["POST"], include_in_schema=False, name=name)
        self.serve = serve
        self.answer: Answer = answer or self._serve_in_threadpool

    async def _serve_in_threadpool(self, request: Request, token: str, building_id: str, body: bytes) -> Response | None:
        assert self.serve is not None
        answer = await run_in_threadpool(self.serve, request.app.state, token, building_id, body)
        return None if answer is None else Response(answer, media_type="application/json")

    def matches(self, scope: Scope) -> tuple[Match, Scope]:
        if scope.get(_HANDED_OVER):
            return Match.NONE, {}
        match, child_scope = super().matches(scope)
        if match is not Match.FULL:  # another method: the documented routes of the path answer it (405)
            return Match.NONE, {}
        child_scope["route"] = self
        return match, child_scope


class _FastPostApp:
    """The ASGI app of a :class:`FastPostRoute` (an object, not a function: Starlette calls it as ASGI)."""

    def __init__(self, route: FastPostRoute) -> None:
        self.route = route

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        request = Request(scope, receive, send)
        app = request.app
        state: State = app.state
        scheme, token = get_authorization_scheme_param(request.headers.get("authorization"))  # as HTTPBearer
        if (
            token
            and scheme.lower() == "bearer"
            and _is_json(request.headers.get("content-type"))
            and not is_admin_token(token, state.settings.admin_tokens)
        ):
            try:
                body = await request.body()
            except StarletteHTTPException:
                raise  # the body limit's 413, as the documented route re-raises it
            except Exception as exc:  # a client gone mid-body: the documented route's answer
                raise StarletteHTTPException(400, "There was an error parsing the body") from exc
            answer = await self.route.answer(request, token, scope["path_params"]["building_id"], body)
            if answer is not None:
                await answer(scope, receive, send)
                return
            receive = _replay(body, receive)
        scope[_HANDED_OVER] = True
        await app.router(scope, receive, send)


def _is_json(content_type: str | None) -> bool:
    """Whether the body is JSON by its content type (``application/json``, parameters allowed); the
    documented route reads more (``+json`` subtypes, no content type at all answers its 422) and gets
    those requests."""
    if not content_type:
        return False
    media = content_type.partition(";")[0].strip().lower()
    return media == "application/json"


def _replay(body: bytes, receive: Receive) -> Receive:
    """A ``receive`` that gives ``body`` (already read) first, then whatever the connection sends."""
    pending = True

    async def replay() -> Message:
        nonlocal pending
        if pending:
            pending = False
            return {"type": "http.request", "body": body, "more_body": False}
        return await receive()

    return replay


def parse_body(model: type[BaseModel], body: bytes, max_rows: int) -> Any:
    """The body as the route's model, or None (the documented route answers): not valid, or perhaps
    more rows than ``max_rows`` (each row is a JSON object, so a body with at most ``max_rows + 1``
    braces has at most ``max_rows`` rows; the documented route refuses a larger batch before it
    validates its rows)."""
    if body.count(b"{") > max_rows + 1:
        return None
    try:
        return model.model_validate_json(body)
    except (ValidationError, ValueError):
        return None


def _authorised_write(session: Session, state: State, *, token: str, building_id: str,
                      write: Callable[[str], Any]) -> Any:
    """Run ``write(token_hash)`` for the gateway token on the path building (401 / 403 as every building
    route). A token seen before: its building row from ``state.gateways``, and ``write`` checks it in its
    transaction (``buildings.TokenNotCurrentError``: the cached row is dropped and the token authorised
    through the database, which answers 401 for a rotated token); else authorised through the database
    first (and cached)."""
    gateways = state.gateways
    token_hash = hash_token(token)
    cached = gateways.get(token_hash)
    from_cache = cached is not None and cached.id == building_id
    if not from_cache:
        _authorize(session, state, token=token, token_hash=token_hash, building_id=building_id)
    try:
        return write(token_hash)
    except buildings.TokenNotCurrentError:
        gateways.drop(token_hash)
        _authorize(session, state, token=token, token_hash=token_hash, building_id=building_id)  # 401 now
        return write(token_hash)
    except InvalidInputError:
        if from_cache:  # 401 / 403 come before a 422: a token no longer valid answers 401
            _authorize(session, state, token=token, token_hash=token_hash, building_id=building_id)
        raise


def _authorize(session: Session, state: State, *, token: str, token_hash: str, building_id: str) -> None:
    building = authorize_building(session, token=token, admin_tokens=state.settings.admin_tokens,
                                  building_id=building_id, plain=True)
    state.gateways.put(token_hash, building)


def serve_readings(state: State, token: str, building_id: str, body: bytes) -> bytes | None:
    """``POST .../readings`` (``routes.readings.post_readings``) for a gateway token and a valid batch."""
    batch = parse_body(FastReadingBatchCreate, body, state.settings.max_batch_rows)
    if batch is None:
        return None
    return to_json(ingest_readings(state, token=token, building_id=building_id, rows=batch.readings))


def ingest_readings(state: State, *, token: str, building_id: str, rows: Sequence[Any],
                    check: Callable[[], object] | None = None) -> dict[str, Any]:
    """Ingest validated readings as ``POST .../readings`` does and return its answer (the counts and
    ``training_run``): a gateway token authorised as above, the admin's as the documented route's
    dependency already did (the decision POST's documented route calls this for it). ``check``: a
    further validation of the request, after authorisation and before anything is written (the
    decision POST's ``at``)."""
    settings = state.settings
    max_past = timedelta(days=settings.max_past_days) if settings.max_past_days else None

    def write(session: Session, token_hash: str | None) -> readings.IngestResult:
        if check is not None:
            check()
        return readings.ingest(
            session, building_id=building_id, readings=rows, max_future=timedelta(hours=settings.max_future_hours),
            max_past=max_past, values_checked=True, token_hash=token_hash,
        )

    with state.sessionmaker() as session:
        if is_admin_token(token, settings.admin_tokens):
            result = write(session, None)
        else:
            result = _authorised_write(session, state, token=token, building_id=building_id,
                                       write=lambda token_hash: write(session, token_hash))
        counter = state.metrics.readings_ingested
        for outcome in ("inserted", "updated", "unchanged"):
            counter.inc(getattr(result, outcome), result=outcome)
        run = _data_trigger(session, building_id=building_id, settings=settings)
    return {
        "inserted": result.inserted, "updated": result.updated, "unchanged": result.unchanged,
        "training_run": None if run is None else {"id": run.id, "status": run.status},
    }


def _data_trigger(session: Session, *, building_id: str, settings: Any) -> training.RunRef | None:
    """After the commit, as the documented route: queue a data-triggered run if this batch completed the
    span, and report the building's active run; a failure of it costs only the ``training_run`` field."""
    try:
        return training.data_trigger(session, building_id=building_id, settings=settings)
    except SQLAlchemyError:
        logger.exception("data trigger check of building %s failed; the readings are stored", building_id)
        session.rollback()
        return None


def serve_forecast(state: State, token: str, building_id: str, body: bytes) -> bytes | None:
    """``POST .../forecasts`` (``routes.forecasts.post_forecast``) for a gateway token and a valid issue."""
    settings = state.settings
    issue = parse_body(ForecastCreate, body, settings.max_batch_rows)
    if issue is None:
        return None
    with state.sessionmaker() as session:
        result = _authorised_write(
            session, state, token=token, building_id=building_id,
            write=lambda token_hash: forecasts.ingest(
                session, building_id=building_id, issued_at=issue.issued_at, points=issue.points,
                values_checked=True, keep_days=settings.forecast_keep_days, token_hash=token_hash,
            ),
        )
    counter = state.metrics.forecast_points_ingested
    for outcome in ("inserted", "updated", "unchanged"):
        counter.inc(getattr(result, outcome), result=outcome)
    return to_json({"inserted": result.inserted, "updated": result.updated, "unchanged": result.unchanged})


def install(app: FastAPI) -> None:
    """Put the fast routes of the readings and forecast POSTs in front of every route of ``app``."""
    app.router.routes.insert(0, FastPostRoute(readings_router.prefix, serve_readings, name="post_readings_fast"))
    app.router.routes.insert(0, FastPostRoute(forecasts_router.prefix, serve_forecast, name="post_forecast_fast"))
