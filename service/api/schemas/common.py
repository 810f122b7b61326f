"""Field types shared by the schemas."""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import AwareDatetime, BeforeValidator, Field


def _iso_text_only(value: Any) -> Any:
    # Lax pydantic would also read a number as Unix seconds; the API contract is ISO 8601 text.
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        raise ValueError("must be an ISO 8601 string with a UTC offset, e.g. 2024-06-01T15:00:00-07:00")
    return value


Timestamp = Annotated[
    AwareDatetime,
    BeforeValidator(_iso_text_only),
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
