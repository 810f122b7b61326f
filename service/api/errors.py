"""The one place that maps errors to HTTP: every error body is ``{"error": {code, message, details}}``.

Domain errors map by class (:data:`STATUS_BY_ERROR`); FastAPI's request validation
errors become ``validation_error`` with row/field/reason details; Starlette's own
HTTP errors (404 no route, 405, 413 ...) keep their status with a code from
:data:`CODE_BY_STATUS`; database connectivity errors, and a database that
refuses writes (read-only transaction, SQLSTATE 25006), become 503 ``database_unavailable``
with ``Retry-After`` and a message per endpoint saying whether a retry is safe (the
transaction was usually rolled back, but when the connection dies after the server
committed, the write landed and only its acknowledgement was lost: docs/reliability.md); a lock
not had within the timeout (SQLite's busy timeout, a Postgres lock timeout or deadlock) is 503
``database_busy`` with a short ``Retry-After``;
anything else is a logged 500 ``internal_error``.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlalchemy import exc as sa_exc
from starlette.exceptions import HTTPException as StarletteHTTPException

from service.domain.errors import (
    AuthenticationRequiredError,
    BatchTooLargeError,
    ConflictError,
    DomainError,
    ErrorDetail,
    InvalidInputError,
    InvalidTokenError,
    NotFoundError,
    PermissionDeniedError,
)

logger = logging.getLogger(__name__)

STATUS_BY_ERROR: dict[type[DomainError], int] = {
    AuthenticationRequiredError: 401,
    PermissionDeniedError: 403,
    NotFoundError: 404,
    ConflictError: 409,
    BatchTooLargeError: 413,
    InvalidInputError: 422,
}

CODE_BY_STATUS: dict[int, str] = {
    400: "bad_request",
    401: "unauthorized",
    403: "forbidden",
    404: "not_found",
    405: "method_not_allowed",
    409: "conflict",
    413: "payload_too_large",
    415: "unsupported_media_type",
    422: "validation_error",
    429: "too_many_requests",
    500: "internal_error",
    503: "service_unavailable",
}

# Errors that mean "the database did not answer", not "the request was wrong".
DATABASE_UNAVAILABLE = (
    sa_exc.OperationalError,
    sa_exc.InterfaceError,
    sa_exc.DisconnectionError,
    sa_exc.TimeoutError,  # connection pool exhausted
)
# SQLSTATEs that mean "the database cannot take writes now" although it answers: 25006
# read_only_sql_transaction (a failover to a standby, default_transaction_read_only). psycopg
# raises it as an InternalError, which would otherwise be a 500.
READ_ONLY_SQLSTATES = frozenset({"25006"})


# A lock that could not be had in time: SQLite's busy timeout ran out ("database is locked"), or a
# Postgres lock timeout, deadlock or serialization failure. The database answers; a writer was in the
# way, so the request is worth retrying soon (503 database_busy, a short Retry-After).
_SQLITE_BUSY_MESSAGES = ("database is locked", "database is busy", "database table is locked")
BUSY_SQLSTATES = frozenset({"55P03", "40P01", "40001"})
BUSY_RETRY_AFTER_S = 1


def is_database_busy(exc: BaseException) -> bool:
    """Tell whether an error means a lock could not be had within the timeout (-> 503 database_busy)."""
    if not isinstance(exc, sa_exc.DBAPIError):
        return False
    if getattr(exc.orig, "sqlstate", None) in BUSY_SQLSTATES:
        return True
    return isinstance(exc, sa_exc.OperationalError) and any(m in str(exc.orig).lower() for m in _SQLITE_BUSY_MESSAGES)


def is_database_unavailable(exc: BaseException) -> bool:
    """Tell whether an error means the database cannot serve the request now (-> 503, retry later)."""
    if isinstance(exc, DATABASE_UNAVAILABLE):
        return True
    return isinstance(exc, sa_exc.DBAPIError) and getattr(exc.orig, "sqlstate", None) in READ_ONLY_SQLSTATES

# The 503 message of each write endpoint (method, route template). A write the database did not
# confirm may have landed (a commit whose acknowledgement was lost), so "nothing was written" is not
# a promise the service can make; each message says what a retry does instead. Reads (GET) write
# nothing (a decision whose record fails is still served), so they just say "retry later".
_UNCONFIRMED = "the database is unavailable or did not confirm the write, so "
_READINGS_UNCONFIRMED = (_UNCONFIRMED + "the batch may or may not be stored; retrying the same request is safe "
                         "(readings ingestion is idempotent)")
UNAVAILABLE_READ_MESSAGE = "the database is unavailable; retry later"
UNAVAILABLE_WRITE_MESSAGES: dict[tuple[str, str], str] = {
    ("POST", "/v1/buildings/{building_id}/readings"): _READINGS_UNCONFIRMED,
    # the readings' message: a retry stores them once and decides again
    ("POST", "/v1/buildings/{building_id}/decision"): _READINGS_UNCONFIRMED,
    ("POST", "/v1/buildings/{building_id}/forecasts"): _UNCONFIRMED
    + "the forecast may or may not be stored; retrying the same request is safe (forecast ingestion is idempotent)",
    ("POST", "/v1/buildings"): _UNCONFIRMED
    + "the building may have been created without its token reaching you: look for it in GET /v1/buildings "
    "before retrying (a retry creates another building)",
    ("POST", "/v1/buildings/{building_id}/models/{version}/promote"): _UNCONFIRMED
    + "the promotion may have taken effect; retrying is safe (it answers 409 if the version is already the champion)",
    ("POST", "/v1/buildings/{building_id}/rollback"): _UNCONFIRMED
    + "the rollback may have taken effect: check the champion (GET .../models) before retrying "
    "(a retry rolls back one step further)",
    ("POST", "/v1/buildings/{building_id}/gateway-token"): _UNCONFIRMED
    + "the token may have been replaced without the new one reaching you: retry (each retry issues a "
    "new token and retires the one before; only the token of the answered request works)",
    ("PUT", "/v1/buildings/{building_id}/control"): _UNCONFIRMED
    + "the change may have taken effect; retrying the same request is safe (values already in force change "
    "nothing and add no audit entry)",
    ("POST", "/v1/buildings/{building_id}/training-runs"): _UNCONFIRMED
    + "the run may have been queued: check GET .../training-runs before retrying "
    "(a retry answers 409 while it is queued or running, else queues another run)",
}
UNAVAILABLE_WRITE_DEFAULT = _UNCONFIRMED + "the request may or may not have taken effect: check before retrying"


def busy_message(method: str, route_template: str | None) -> str:
    """Return the 503 ``database_busy`` message: another write held the database's lock for longer than
    the lock timeout; what a retry does is as for ``database_unavailable``."""
    head = "the database is busy (another write held its lock past the timeout); "
    if method in ("GET", "HEAD", "OPTIONS"):
        return head + "retry shortly"
    return head + unavailable_message(method, route_template)


def unavailable_message(method: str, route_template: str | None) -> str:
    """Return the 503 ``database_unavailable`` message of a request (see :data:`UNAVAILABLE_WRITE_MESSAGES`)."""
    if method in ("GET", "HEAD", "OPTIONS"):
        return UNAVAILABLE_READ_MESSAGE
    return UNAVAILABLE_WRITE_MESSAGES.get((method, route_template or ""), UNAVAILABLE_WRITE_DEFAULT)


MAX_DETAILS = 1000  # a 10,000-row batch of garbage should not answer with a 10 MB error body


def error_body(code: str, message: str, details: Iterable[Mapping[str, Any]] = ()) -> dict[str, Any]:
    """Return the error body."""
    return {"error": {"code": code, "message": message, "details": list(details)}}


def error_response(
    status: int,
    code: str,
    message: str,
    details: Sequence[Mapping[str, Any]] = (),
    headers: Mapping[str, str] | None = None,
) -> JSONResponse:
    """Return a JSON error response with the service's error body."""
    if len(details) > MAX_DETAILS:
        message = f"{message} (first {MAX_DETAILS} of {len(details)} problems shown)"
        details = details[:MAX_DETAILS]
    return JSONResponse(error_body(code, message, details), status_code=status, headers=dict(headers or {}))


def status_of(error: DomainError) -> int:
    """Return the HTTP status of a domain error (by its class, most specific first)."""
    for cls in type(error).__mro__:
        if cls in STATUS_BY_ERROR:
            return STATUS_BY_ERROR[cls]  # type: ignore[index]
    return 400


def validation_details(errors: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Turn pydantic/FastAPI error entries into row/field/reason details.

    ``loc`` ``("body", "readings", 3, "zone_temp_c")`` becomes row 3, field
    ``zone_temp_c``; ``("query", "start")`` becomes field ``start``.
    """
    details: list[dict[str, Any]] = []
    for err in errors:
        loc = list(err.get("loc", ()))
        kind = err.get("type", "")
        if kind == "json_invalid":
            ctx = err.get("ctx") or {}
            where = loc[1] if len(loc) > 1 else "?"
            details.append(
                ErrorDetail(
                    reason=f"invalid JSON: {ctx.get('error', 'decode error')} at position {where}"
                ).as_dict()
            )
            continue
        if loc and loc[0] in ("body", "query", "path", "header", "cookie"):
            loc = loc[1:]
        row: int | None = None
        for i, part in enumerate(loc):
            if isinstance(part, int):
                row, loc = part, loc[i + 1 :]
                break
        field = ".".join(str(p) for p in loc) or None
        details.append(
            ErrorDetail(row=row, field=field, reason=_reason(kind, str(err.get("msg", "")))).as_dict()
        )
    return details


def _reason(kind: str, msg: str) -> str:
    if kind == "extra_forbidden":
        return "unknown field"
    if kind == "missing":
        return "field required"
    for prefix in ("Value error, ", "Assertion failed, "):
        if msg.startswith(prefix):
            return msg[len(prefix) :]
    return msg


# The RFC 6750 (section 3) challenge of each authentication/authorisation error: no token, no error code;
# a token that is not valid (unknown, rotated away), 401 invalid_token; a valid token without the right
# to the resource (another building's, a gateway's on an admin operation), 403 insufficient_scope.
BEARER_REALM = "modnn"
CHALLENGE_BY_ERROR: dict[type[DomainError], str] = {
    InvalidTokenError: f'Bearer realm="{BEARER_REALM}", error="invalid_token"',
    AuthenticationRequiredError: f'Bearer realm="{BEARER_REALM}"',
    PermissionDeniedError: f'Bearer realm="{BEARER_REALM}", error="insufficient_scope"',
}


def challenge_of(error: DomainError) -> str | None:
    """Return the ``WWW-Authenticate`` value of a domain error (most specific class first), or None."""
    for cls in type(error).__mro__:
        if cls in CHALLENGE_BY_ERROR:
            return CHALLENGE_BY_ERROR[cls]  # type: ignore[index]
    return None


async def _domain_error(_request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, DomainError)
    challenge = challenge_of(exc)
    headers = {"WWW-Authenticate": challenge} if challenge else None
    return error_response(status_of(exc), exc.code, exc.message, [d.as_dict() for d in exc.details], headers)


async def _request_validation_error(_request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    details = validation_details(exc.errors())
    return error_response(
        422, "validation_error", f"{len(details)} invalid field(s) in request; nothing was written", details
    )


async def _http_error(_request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, StarletteHTTPException)
    cause = exc.__cause__
    if exc.status_code == 400 and isinstance(cause, ValueError | RecursionError):
        # FastAPI answers 422 for a body that is not JSON, but 400 when the decoder fails otherwise
        # (not UTF-8, nested too deeply, an integer of more than 4300 digits): all are an invalid
        # JSON body to a client, so they get the same documented answer.
        if isinstance(cause, UnicodeDecodeError):
            reason = f"invalid JSON: the body is not UTF-8 text ({cause.reason} at byte {cause.start})"
        elif isinstance(cause, RecursionError):
            reason = "invalid JSON: nested too deeply"
        else:
            reason = f"invalid JSON: {cause}"
        return error_response(
            422, "validation_error", "1 invalid field(s) in request; nothing was written", [ErrorDetail(reason=reason).as_dict()]
        )
    code = CODE_BY_STATUS.get(exc.status_code, "http_error")
    message = exc.detail if isinstance(exc.detail, str) else code.replace("_", " ")
    return error_response(exc.status_code, code, message, headers=exc.headers)


async def _database_unavailable(request: Request, exc: Exception) -> JSONResponse:
    template = getattr(request.scope.get("route"), "path", None)
    if is_database_busy(exc):
        logger.warning("database busy during %s %s: %s", request.method, request.url.path, exc)
        return error_response(
            503, "database_busy", busy_message(request.method, template), headers={"Retry-After": str(BUSY_RETRY_AFTER_S)}
        )
    logger.warning("database unavailable during %s %s: %s", request.method, request.url.path, exc)
    return error_response(
        503, "database_unavailable", unavailable_message(request.method, template), headers={"Retry-After": "5"}
    )


async def _database_error(request: Request, exc: Exception) -> JSONResponse:
    # Other DBAPI errors: a read-only database is unavailable for writes (503); the rest are bugs (500).
    if is_database_unavailable(exc):
        return await _database_unavailable(request, exc)
    return await _internal_error(request, exc)


async def _internal_error(request: Request, exc: Exception) -> JSONResponse:
    logger.exception("unhandled error during %s %s", request.method, request.url.path, exc_info=exc)
    return error_response(500, "internal_error", "internal error; the failure was logged")


def install_error_handlers(app: FastAPI) -> None:
    """Register every error mapping on the app."""
    app.add_exception_handler(DomainError, _domain_error)
    app.add_exception_handler(RequestValidationError, _request_validation_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    for exc_type in DATABASE_UNAVAILABLE:
        app.add_exception_handler(exc_type, _database_unavailable)
    app.add_exception_handler(sa_exc.InternalError, _database_error)
    app.add_exception_handler(Exception, _internal_error)
