"""Reusable request dependencies and their ``Annotated`` aliases.

Later routers (decisions, training runs, models, audit) use these:

- ``SessionDep``: a SQLAlchemy session for the request (closed, and rolled back if
  not committed, at the end).
- ``SettingsDep``, ``MetricsDep``: the app's settings and metrics.
- ``PrincipalDep``: who is calling (admin or a building's gateway); 401 without a
  bearer token, 401 ``invalid_token`` with an unknown one (never issued, or rotated away).
- ``AdminDep``: the admin; 403 (``insufficient_scope``) for a gateway token.
- ``BuildingAccessDep``: the ``{building_id}`` path building, if the caller is the
  admin or that building's gateway (403 otherwise; 404 for the admin if it does not exist).

The answers follow RFC 6750 section 3.1: 401 when the request carries no valid token (the client
must get one), 403 when a valid token lacks the right to the resource (service.api.errors sets the
``WWW-Authenticate`` challenge of each).
- ``RecordedDecisionsDep``: every decision this process served before the request is in the
  database (the recorder flushed); declared first, before any session reads.
- :func:`authorize_building`: that check as a function; the decision route calls it inside its one
  thread-pool call (the decision's hot path: no dependency hop).
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable, Iterator, Sequence
from dataclasses import dataclass
from datetime import datetime
from typing import Annotated, Any, Literal

from fastapi import Depends, Path, Query, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy.orm import Session

from service.api.schemas.common import Timestamp
from service.config import Settings
from service.domain import buildings
from service.domain.errors import (
    AuthenticationRequiredError,
    BatchTooLargeError,
    ErrorDetail,
    InvalidInputError,
    InvalidTokenError,
    PermissionDeniedError,
)
from service.domain.metrics import Metrics
from service.domain.security import is_admin_token
from service.storage.models import Building


# Trivial dependencies are async so FastAPI does not hop to the threadpool for them.
async def get_settings(request: Request) -> Settings:
    """Return the app's settings."""
    return request.app.state.settings  # type: ignore[no-any-return]


async def get_metrics(request: Request) -> Metrics:
    """Return the app's metrics."""
    return request.app.state.metrics  # type: ignore[no-any-return]


def get_session(request: Request) -> Iterator[Session]:
    """Yield a session for the request; it is closed (uncommitted work rolled back) afterwards."""
    with request.app.state.sessionmaker() as session:
        yield session


def flush_decision_records(request: Request) -> None:
    """Wait until the decisions this process served before the request are written (DecisionRecorder).

    Must run before the request's session reads anything: a SQLite read transaction sees the
    database as it was at its first read, so a record written after the authorisation query (by the
    flush) would be missing from the same transaction's reads. Declared as a route's first parameter,
    FastAPI resolves it before the session and the authorisation.
    """
    request.app.state.recorder.flush()


SettingsDep = Annotated[Settings, Depends(get_settings)]
MetricsDep = Annotated[Metrics, Depends(get_metrics)]
SessionDep = Annotated[Session, Depends(get_session)]
RecordedDecisionsDep = Annotated[None, Depends(flush_decision_records)]

bearer_scheme = HTTPBearer(
    auto_error=False,
    description="The admin token (MODNN_ADMIN_TOKEN) or a building's gateway token.",
)


@dataclass(frozen=True)
class Principal:
    """The caller: the admin, or the gateway of one building."""

    role: Literal["admin", "gateway"]
    building_id: str | None = None

    @property
    def is_admin(self) -> bool:
        """Tell whether the caller holds the admin token."""
        return self.role == "admin"

    @property
    def actor(self) -> str:
        """Return a short name for audit logs ("admin" or "gateway:<building id>")."""
        return "admin" if self.is_admin else f"gateway:{self.building_id}"


def get_principal(
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer_scheme)],
    session: SessionDep,
    settings: SettingsDep,
) -> Principal:
    """Resolve the bearer token to a principal (401 if missing or unknown)."""
    token = credentials.credentials if credentials is not None else ""
    principal, _ = resolve_token(session, token=token, admin_tokens=settings.admin_tokens)
    return principal


UNKNOWN_TOKEN = "unknown or revoked token"


def resolve_token(
    session: Session, *, token: str, admin_tokens: Sequence[str], plain: bool = False
) -> tuple[Principal, Building | None]:
    """The one statement of who a bearer token is: (the admin, None) or (a gateway, its building).

    401 if missing, 401 ``invalid_token`` if unknown (constant-time comparison with the admin tokens, the
    current one and during a rotation the previous one; a gateway token is looked up by its hash, one
    indexed query).
    """
    if not token:
        raise AuthenticationRequiredError("missing bearer token: send 'Authorization: Bearer <token>'")
    if is_admin_token(token, admin_tokens):
        return Principal(role="admin"), None
    building = buildings.get_by_gateway_token(session, token=token, plain=plain)
    if building is None:
        raise InvalidTokenError(UNKNOWN_TOKEN)
    return Principal(role="gateway", building_id=building.id), building


PrincipalDep = Annotated[Principal, Depends(get_principal)]


def require_admin(principal: PrincipalDep) -> Principal:
    """Return the principal if it is the admin, else 403."""
    if not principal.is_admin:
        raise PermissionDeniedError("this operation needs the admin token")
    return principal


AdminDep = Annotated[Principal, Depends(require_admin)]


def get_accessible_building(
    building_id: Annotated[str, Path(description="Building id (uuid)")],
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer_scheme)],
    session: SessionDep,
    settings: SettingsDep,
) -> Building:
    """Return the path's building if the caller may use it (:func:`authorize_building`)."""
    return authorize_building(
        session,
        token=credentials.credentials if credentials is not None else "",
        admin_tokens=settings.admin_tokens,
        building_id=building_id,
    )


BuildingAccessDep = Annotated[Building, Depends(get_accessible_building)]


def authorize_building(
    session: Session, *, token: str, admin_tokens: Sequence[str], building_id: str, plain: bool = False
) -> Building:
    """Return the path building if ``token`` may use it (every building route and the decision's).

    401 as :func:`resolve_token` (missing or unknown token), 403 for another building's
    gateway (the same answer whether or not the path building exists: a gateway learns nothing
    about others), 404 for the admin if it does not exist. A gateway token costs one query: the
    building found by the token's hash IS the path building. ``plain``: a gateway's building comes
    back as its read-only row (``buildings.get_by_gateway_token``), for a caller that only reads it.
    """
    principal, building = resolve_token(session, token=token, admin_tokens=admin_tokens, plain=plain)
    if principal.is_admin:
        return buildings.get(session, building_id=building_id)
    assert building is not None
    if building.id != building_id:
        raise PermissionDeniedError("this token does not grant access to this building")
    return building


def batch_row_limit(key: str) -> Callable[..., Awaitable[None]]:
    """Return a dependency answering 413 when the JSON body's ``key`` list is longer than the limit.

    It runs before the body is validated (FastAPI has already parsed the JSON and
    Starlette caches it), so an oversized batch is refused without validating its rows.
    """

    async def check(request: Request, settings: SettingsDep) -> None:
        try:
            body: Any = await request.json()
        except ValueError:
            return  # FastAPI reports the malformed JSON itself
        rows = body.get(key) if isinstance(body, dict) else None
        if isinstance(rows, list) and len(rows) > settings.max_batch_rows:
            raise BatchTooLargeError(
                f"batch has {len(rows)} {key}; at most {settings.max_batch_rows} per request (MODNN_MAX_BATCH_ROWS)"
            )

    return check


ReadingsRowLimitDep = Annotated[None, Depends(batch_row_limit("readings"))]
ForecastRowLimitDep = Annotated[None, Depends(batch_row_limit("points"))]


# The optional [start, end) of the paged GETs (readings, decisions).
RangeStart = Annotated[
    Timestamp | None, Query(description="inclusive; before end when both are given", examples=["2024-06-01T00:00:00Z"])
]
RangeEnd = Annotated[
    Timestamp | None, Query(description="exclusive; after start when both are given", examples=["2024-06-02T00:00:00Z"])
]


def check_range(start: datetime | None, end: datetime | None) -> None:
    """Refuse ``start >= end`` (when both are given) with the 422 naming ``start``."""
    if start is not None and end is not None and start >= end:
        raise InvalidInputError("start must be before end", [ErrorDetail(field="start", reason="must be before end")])
