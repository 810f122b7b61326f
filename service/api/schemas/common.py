"""Field types shared by the schemas."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Annotated, Any

from pydantic import AfterValidator, AwareDatetime, BeforeValidator, Field

# Accepted instants, in UTC. Outside them the UTC conversion or the service's own arithmetic
# (an interval's end, a horizon) overflows Python's datetime: 0001-01-01T00:00+01:00 or
# 9999-12-31T23:45-01:00 were 500s.
EARLIEST = datetime(1900, 1, 1, tzinfo=UTC)
LATEST = datetime(9000, 1, 1, tzinfo=UTC)


def _iso_text_only(value: Any) -> Any:
    # Lax pydantic would also read a number as Unix seconds; the API contract is ISO 8601 text.
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        raise ValueError("must be an ISO 8601 string with a UTC offset, e.g. 2024-06-01T15:00:00-07:00")
    return value


def _in_range(value: datetime) -> datetime:
    try:
        utc = value.astimezone(UTC)
    except OverflowError:
        utc = None
    if utc is None or not EARLIEST <= utc < LATEST:
        raise ValueError(f"must lie between {EARLIEST:%Y-%m-%d} and {LATEST:%Y-%m-%d} UTC")
    return value


Timestamp = Annotated[
    AwareDatetime,
    BeforeValidator(_iso_text_only),
    AfterValidator(_in_range),
    Field(
        description="ISO 8601 with a UTC offset; stored and returned in UTC",
        examples=["2024-06-01T15:00:00-07:00"],
    ),
]


def bounded(low: float, high: float, unit: str, example: float) -> Any:
    """Return a strict, finite float field type with an inclusive physical range."""
    return Annotated[
        float,
        Field(
            strict=True,  # no "21.5" strings or booleans; ints are fine
            allow_inf_nan=False,
            ge=low,
            le=high,
            description=f"{unit}, within [{low:g}, {high:g}]",
            examples=[example],
        ),
    ]
