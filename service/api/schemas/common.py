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


# --- what the OpenAPI document says of a timestamp ------------------------------------------------
# The patterns state the accepted text as RFC 3339 (``format: date-time``) narrowed to what validation
# takes: an offset is required, and the instant lies in [EARLIEST, LATEST) UTC. Years 1901-8998 are in
# that range whatever the offset (up to a day either way); the first and last day of the range are
# accepted too but left out of the pattern. Validation itself stays pydantic's (it also reads a few
# other ISO 8601 spellings, e.g. a space for the "T" or a "+0530" offset) and the domain's.


def digit_range(low: int, high: int) -> str:
    """Return a regular expression matching the integers ``low..high`` written with as many digits as ``high``
    (zero-padded), e.g. ``digit_range(1901, 2026)`` for those years."""
    width = len(str(high))
    if not 0 <= low <= high:
        raise ValueError(f"bad range {low}..{high}")

    def digits(lo: str, hi: str) -> str:  # one digit position
        return lo if lo == hi else f"[{lo}-{hi}]"

    def then(head: str, tail: str) -> str:
        return head + (f"(?:{tail})" if "|" in tail else tail)

    def any_digits(n: int) -> str:
        return "" if n == 0 else "[0-9]" if n == 1 else f"[0-9]{{{n}}}"

    def span(lo: str, hi: str) -> str:
        if lo == hi:
            return lo
        if len(lo) == 1:
            return digits(lo, hi)
        rest = len(lo) - 1
        if lo[1:] == "0" * rest and hi[1:] == "9" * rest:  # a whole block: [a-b][0-9]...
            return digits(lo[0], hi[0]) + any_digits(rest)
        if lo[0] == hi[0]:
            return then(lo[0], span(lo[1:], hi[1:]))
        parts = [then(lo[0], span(lo[1:], "9" * rest))]
        if int(hi[0]) - int(lo[0]) > 1:
            parts.append(digits(str(int(lo[0]) + 1), str(int(hi[0]) - 1)) + any_digits(rest))
        parts.append(then(hi[0], span("0" * rest, hi[1:])))
        return "|".join(parts)

    return f"(?:{span(str(low).zfill(width), str(high))})"


_DATE = "-(?:0[1-9]|1[0-2])-(?:0[1-9]|[12][0-9]|3[01])"
_ANY_TIME = r"T(?:[01][0-9]|2[0-3]):[0-5][0-9]:[0-5][0-9](?:\.[0-9]+)?(?:Z|[+-](?:[01][0-9]|2[0-3]):[0-5][0-9])"
# On the 15-minute grid of UTC: a local time at minute 00/15/30/45 with zero seconds, and an offset of
# whole quarter hours (every offset in use); an instant on the grid in another spelling (e.g. 10:07 at
# +00:07) is accepted too, but not stated.
_GRID_TIME = r"T(?:[01][0-9]|2[0-3]):(?:00|15|30|45):00(?:Z|[+-](?:[01][0-9]|2[0-3]):(?:00|15|30|45))"
FIRST_YEAR, LAST_YEAR = EARLIEST.year + 1, LATEST.year - 2


def timestamp_pattern(*, grid: bool = False, first_year: int = FIRST_YEAR, last_year: int = LAST_YEAR) -> str:
    """Return the pattern of a timestamp's text (``grid``: on the 15-minute grid) with years in the range."""
    return f"^{digit_range(first_year, last_year)}{_DATE}{_GRID_TIME if grid else _ANY_TIME}$"


TIMESTAMP_PATTERN = timestamp_pattern()
GRID_TIMESTAMP_PATTERN = timestamp_pattern(grid=True)
GRID_RULE = "on the 15-minute grid of UTC (minute 00/15/30/45, zero seconds)"

Timestamp = Annotated[
    AwareDatetime,
    BeforeValidator(_iso_text_only),
    AfterValidator(_in_range),
    Field(
        description=f"ISO 8601 with a UTC offset, between {EARLIEST:%Y-%m-%d} and {LATEST:%Y-%m-%d} UTC; "
        "stored and returned in UTC",
        # No example here: each use gives its own, so that a start and an end do not share one.
        json_schema_extra={"pattern": TIMESTAMP_PATTERN},
    ),
]
# A timestamp that must lie on the grid (a reading's, a forecast point's). The grid itself is checked
# where it was before (the domain's check_timestamps, with its row-by-row 422); the type only states it.
GridTimestamp = Annotated[
    Timestamp,
    Field(
        description=f"ISO 8601 with a UTC offset, {GRID_RULE}; stored and returned in UTC",
        examples=["2024-06-01T15:15:00-07:00"],
        json_schema_extra={"pattern": GRID_TIMESTAMP_PATTERN},
    ),
]


# Text with a character that is not blank: one that neither Python's str.strip() (what validation
# uses) nor ECMA-262's \s (what a JSON Schema pattern means) takes for white space.
NOT_BLANK_PATTERN = r"[^\s\x1c-\x1f\x85]"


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
