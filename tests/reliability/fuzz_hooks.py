"""schemathesis hooks of the fuzz tests: the rules between two values that JSON Schema cannot state.

The OpenAPI document states each parameter's and field's own constraints (formats, patterns, ranges).
Some rules relate two of them and are only in the descriptions: ``start`` before ``end`` (readings,
decisions, forecasts, the dashboard series), ``end`` at most a span after ``start`` (forecasts 31 days,
the series 400 days), and a training run's ``data_start`` before its ``data_end``. Drawn independently,
a pair nearly never meets the span rules, so every schema-valid request of GET .../forecasts would be
refused with a 422 and the handler never fuzzed. These hooks move a generated end that breaks them to a
drawn point within the span after the start (the generated start kept); a pair that already meets them,
or a value that is no timestamp (a negative case), is left alone.

Imported by tests/reliability/test_fuzz_api.py (registering it for the in-process runs) and loaded by
the ``schemathesis run`` it starts (``SCHEMATHESIS_HOOKS=tests.reliability.fuzz_hooks``).
"""

from __future__ import annotations

from datetime import datetime, timedelta
from typing import Any

import schemathesis
from hypothesis import strategies as st

from service.api.routes.dashboard import MAX_SERIES_SPAN
from service.api.schemas.common import LATEST
from service.domain.forecasts import MAX_RANGE

TRAINING_RUNS = ("POST", "/v1/buildings/{building_id}/training-runs")
NO_LIMIT = timedelta(days=366)  # where only start < end is required: any end within a year after start
# (method, path) -> the longest span end - start the operation accepts
SPANS: dict[tuple[str, str], timedelta] = {
    ("GET", "/v1/buildings/{building_id}/readings"): NO_LIMIT,
    ("GET", "/v1/buildings/{building_id}/decisions"): NO_LIMIT,
    ("GET", "/v1/buildings/{building_id}/forecasts"): MAX_RANGE,
    ("GET", "/v1/dashboard/buildings/{building_id}/series"): MAX_SERIES_SPAN,
}


def _instant(value: Any) -> datetime | None:
    if not isinstance(value, str):
        return None
    try:
        parsed = datetime.fromisoformat(value)
    except ValueError:
        return None
    return parsed if parsed.tzinfo is not None else None


def consistent_range(
    values: Any, span: timedelta, keys: tuple[str, str] = ("start", "end")
) -> st.SearchStrategy[Any]:
    """``values`` with its end key within ``span`` after its start key (drawn), if the two given break the rules."""
    if not isinstance(values, dict):
        return st.just(values)
    first, last = keys
    start, end = _instant(values.get(first)), _instant(values.get(last))
    if start is None or end is None or start < end <= start + span:
        return st.just(values)
    room = min(span, LATEST - start - timedelta(minutes=1))  # the end stays before the latest accepted instant
    if room <= timedelta(0):
        return st.just(values)
    minutes = st.integers(min_value=1, max_value=max(1, int(room.total_seconds() // 60)))
    return minutes.map(lambda m: {**values, last: (start + timedelta(minutes=m)).isoformat()})


@schemathesis.hook
def flatmap_query(context: Any, query: dict[str, Any] | None) -> st.SearchStrategy[dict[str, Any] | None]:
    """Keep ``start``/``end`` of the operations in :data:`SPANS` consistent (see the module docstring)."""
    operation = getattr(context, "operation", None)
    span = SPANS.get((operation.method.upper(), operation.path)) if operation is not None else None
    return consistent_range(query, span) if span is not None else st.just(query)


@schemathesis.hook
def flatmap_body(context: Any, body: Any) -> st.SearchStrategy[Any]:
    """Keep a training run's ``data_start`` before its ``data_end``."""
    operation = getattr(context, "operation", None)
    if operation is None or (operation.method.upper(), operation.path) != TRAINING_RUNS:
        return st.just(body)
    return consistent_range(body, NO_LIMIT, ("data_start", "data_end"))
