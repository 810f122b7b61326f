"""The one error body every non-2xx response has."""

from __future__ import annotations

from pydantic import BaseModel, Field


class ErrorDetailPublic(BaseModel):
    """One problem: the batch row and field it is in (null when not applicable), and why."""

    row: int | None = Field(default=None, examples=[3])
    field: str | None = Field(default=None, examples=["zone_temp_c"])
    reason: str = Field(examples=["Input should be less than or equal to 60"])


class ErrorInfo(BaseModel):
    """A stable snake_case code, a human-readable message, and the problems found."""

    code: str = Field(examples=["validation_error"])
    message: str = Field(examples=["1 invalid field(s) in request; nothing was written"])
    details: list[ErrorDetailPublic] = Field(default_factory=list)


class ErrorResponse(BaseModel):
    """``{"error": {"code", "message", "details": [...]}}``."""

    error: ErrorInfo


def error_responses(*statuses: int) -> dict[int | str, dict[str, object]]:
    """Return the ``responses=`` entries documenting these error statuses in OpenAPI."""
    descriptions = {
        401: "No bearer token (code unauthorized), or one that is not valid: unknown, or rotated away "
        '(code invalid_token; WWW-Authenticate: Bearer error="invalid_token")',
        403: "A valid token without the right to this resource: another building's gateway token, or a gateway "
        'token on an admin operation (code forbidden; WWW-Authenticate: Bearer error="insufficient_scope")',
        404: "Not found (code not_found)",
        409: "Conflicts with the current state (code conflict)",
        413: "Body or batch too large (code payload_too_large)",
        422: "Invalid request; details name row, field and reason (code validation_error)",
        429: "Ingestion rate limit of this token exceeded; nothing was written; see Retry-After (code too_many_requests)",
        503: "Database unavailable or the write not confirmed (code database_unavailable), or a write lock not "
        "had within the lock timeout (code database_busy, Retry-After 1); the message says whether a retry is safe",
    }
    challenge = {
        "WWW-Authenticate": {
            "description": 'The RFC 6750 challenge: Bearer realm="modnn", with error="invalid_token" (401, a '
            'token was given) or error="insufficient_scope" (403)',
            "schema": {"type": "string"},
        }
    }
    return {
        status: {"model": ErrorResponse, "description": descriptions[status], **({"headers": challenge} if status in (401, 403) else {})}
        for status in statuses
    }
