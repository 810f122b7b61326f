"""Domain errors. Each carries a stable snake_case ``code``; ``service.api.errors`` maps them to HTTP.

``details`` items have the shape ``{"row": int | None, "field": str | None, "reason": str}``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class ErrorDetail:
    """One problem in a request: the row (batch index) and field it is in, and why."""

    reason: str
    field: str | None = None
    row: int | None = None

    def as_dict(self) -> dict[str, Any]:
        """Return the detail as it appears in an error body."""
        return {"row": self.row, "field": self.field, "reason": self.reason}


class DomainError(Exception):
    """Base of the errors the domain raises on purpose."""

    code = "domain_error"

    def __init__(self, message: str, details: list[ErrorDetail] | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.details = details or []


class NotFoundError(DomainError):
    """A resource does not exist (or is not visible to the caller)."""

    code = "not_found"


class InvalidInputError(DomainError):
    """The request is well-formed but its content breaks a rule (e.g. duplicate timestamps)."""

    code = "validation_error"


class BatchTooLargeError(DomainError):
    """A batch has more rows than the configured limit."""

    code = "payload_too_large"


class ConflictError(DomainError):
    """The request conflicts with the current state (e.g. promoting a rejected model)."""

    code = "conflict"


class AuthenticationRequiredError(DomainError):
    """No bearer token was given."""

    code = "unauthorized"


class InvalidTokenError(AuthenticationRequiredError):
    """A bearer token was given but is no token of the service: unknown, or rotated away (revoked)."""

    code = "invalid_token"


class PermissionDeniedError(DomainError):
    """The bearer token is valid but does not grant access to this resource (another building, an admin operation)."""

    code = "forbidden"
