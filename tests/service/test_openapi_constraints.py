"""The OpenAPI document states what validation enforces, and validation did not loosen for it.

Each case is a request the document now calls invalid (a pattern, range, enum, ``if``/``then``, a batch
over ``maxItems``): the body or parameter is checked against the document's own schema (it must be
invalid there) and sent (the same 422 naming the field as before, or the 413). A valid twin of each must
be valid in the schema and accepted. The timestamp patterns are checked against validation by drawing
strings from them (every one is accepted, and on the grid when the pattern says so).
"""

from __future__ import annotations

import re
from datetime import UTC, datetime, timedelta
from typing import Any

import jsonschema_rs
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import TypeAdapter, ValidationError

from service.api.schemas.common import (
    FIRST_YEAR,
    GRID_TIMESTAMP_PATTERN,
    LAST_YEAR,
    TIMESTAMP_PATTERN,
    Timestamp,
    digit_range,
)
from service.domain import buildings as buildings_domain
from service.domain.readings import is_on_grid
from tests.conftest import T0, reading

TIMESTAMP = TypeAdapter(Timestamp)


def _validator(document: dict[str, Any], schema: dict[str, Any]) -> Any:
    return jsonschema_rs.validator_for({**schema, "components": document["components"]}, validate_formats=True)


def _body_schema(document: dict[str, Any], method: str, path: str) -> dict[str, Any]:
    return document["paths"][path][method]["requestBody"]["content"]["application/json"]["schema"]  # type: ignore[no-any-return]


def _query_schema(document: dict[str, Any], path: str, name: str) -> dict[str, Any]:
    (parameter,) = [p for p in document["paths"][path]["get"]["parameters"] if p["name"] == name]
    return parameter["schema"]  # type: ignore[no-any-return]


@pytest.fixture
def document(client) -> dict[str, Any]:  # type: ignore[no-untyped-def]
    return client.get("/openapi.json").json()  # type: ignore[no-any-return]


def test_digit_range_matches_exactly_the_range() -> None:
    for low, high in [(1901, 8998), (1901, 2026), (0, 9), (5, 5), (10, 99), (1999, 2000), (123, 4567)]:
        pattern = re.compile(f"^{digit_range(low, high)}$")
        width = len(str(high))
        assert [n for n in range(10**width) if pattern.match(str(n).zfill(width))] == list(range(low, high + 1))


def _valid_date(text: str) -> bool:
    try:
        datetime.fromisoformat(text)
    except ValueError:
        return False  # a day the month does not have: the format (date-time) excludes it
    return True


@settings(max_examples=300, deadline=None, derandomize=True, database=None)
@given(text=st.from_regex(TIMESTAMP_PATTERN, fullmatch=True).filter(_valid_date))
def test_every_text_the_timestamp_pattern_admits_is_accepted(text: str) -> None:
    TIMESTAMP.validate_python(text)


@settings(max_examples=300, deadline=None, derandomize=True, database=None)
@given(text=st.from_regex(GRID_TIMESTAMP_PATTERN, fullmatch=True).filter(_valid_date))
def test_every_text_the_grid_pattern_admits_is_accepted_and_on_the_grid(text: str) -> None:
    assert is_on_grid(TIMESTAMP.validate_python(text))


def test_the_timestamp_bounds_are_those_validation_takes() -> None:
    # The first and last year of the pattern are valid whatever the offset; the year outside is not.
    for text in (f"{FIRST_YEAR}-01-01T00:00:00+23:59", f"{LAST_YEAR}-12-31T23:59:59-23:59"):
        TIMESTAMP.validate_python(text)
    for text in ("1899-12-31T23:59:59Z", "9000-01-01T00:00:00Z"):
        with pytest.raises(ValidationError):
            TIMESTAMP.validate_python(text)


def test_the_settings_limits_are_in_the_document(document: dict[str, Any], settings) -> None:  # type: ignore[no-untyped-def]
    schemas = document["components"]["schemas"]
    assert schemas["ReadingBatchCreate"]["properties"]["readings"]["maxItems"] == settings.max_batch_rows
    assert schemas["ForecastCreate"]["properties"]["points"]["maxItems"] == settings.max_batch_rows
    pattern = schemas["ReadingCreate"]["properties"]["timestamp"]["pattern"]
    this_year = datetime.now(UTC).year
    assert re.match(pattern, f"{this_year}-01-01T00:00:00Z")
    assert not re.match(pattern, f"{this_year + 2}-01-01T00:00:00Z")  # past MODNN_MAX_FUTURE_HOURS
    control = schemas["ControlSettingsCreate"]["properties"]
    for name, bound in buildings_domain.CONTROL_BOUNDS.items():
        low = "exclusiveMinimum" if bound.low_open else "minimum"
        assert (control[name][low], control[name]["maximum"]) == (bound.low, bound.high), name
    assert control["mode"]["enum"] == list(buildings_domain.CONTROL_MODES)


def _refused(response: Any, status: int, field: str | None) -> None:
    assert response.status_code == status, response.text
    if field is not None:
        assert field in [d["field"] for d in response.json()["error"]["details"]], response.text


BUILDING = {"name": "x", "timezone": "UTC"}
# (method, path, bad body, the field 422 names, a valid twin)
BODY_CASES: list[tuple[str, str, Any, str, Any]] = [
    ("post", "/v1/buildings", {**BUILDING, "timezone": "Mars/Olympus_Mons"}, "timezone", BUILDING),
    ("post", "/v1/buildings", {**BUILDING, "name": "   "}, "name", {**BUILDING, "name": " x "}),
    ("post", "/v1/buildings", {**BUILDING, "peak": {"start": "15:00:00+01:00"}}, "peak.start",
     {**BUILDING, "peak": {"start": "15:00", "end": "18:30"}}),
    ("post", "/v1/buildings", {**BUILDING, "control": {"comfort_weight": 0}}, "control.comfort_weight",
     {**BUILDING, "control": {"comfort_weight": 0.5}}),
    ("post", "/v1/buildings", {**BUILDING, "control": {"mode": "bang-bang"}}, "control.mode",
     {**BUILDING, "control": {"mode": "policy"}}),
    ("put", "/v1/buildings/{building_id}/control", {"peak_price": 0.5, "reason": "r"}, "peak_price", {"peak_price": 1, "reason": "r"}),
    ("put", "/v1/buildings/{building_id}/control", {"comfort_weight": None, "reason": "r"}, "comfort_weight",
     {"comfort_weight": 60, "reason": "r"}),
    ("put", "/v1/buildings/{building_id}/control", {"demand_weight": 1, "reason": " \t"}, "reason", {"demand_weight": 1, "reason": "r"}),
    ("post", "/v1/buildings/{building_id}/readings", {"readings": [reading(T0 + timedelta(minutes=7))]}, "timestamp",
     {"readings": [reading(T0)]}),
    ("post", "/v1/buildings/{building_id}/training-runs", {"kinds": ["modnn", "modnn"]}, None, {"kinds": ["modnn"]}),
    ("post", "/v1/buildings/{building_id}/models/{version}/promote", {"force": True, "reason": " "}, "reason", None),
]


@pytest.mark.parametrize(("method", "path", "bad", "field", "good"), BODY_CASES,
                         ids=[f"{m} {p} {f}" for m, p, _, f, _ in BODY_CASES])
def test_what_the_schema_refuses_validation_refuses(  # type: ignore[no-untyped-def]
    client, document, make_building, admin_headers, method, path, bad, field, good
) -> None:
    b = make_building()
    schema = _validator(document, _body_schema(document, method, path))
    assert not schema.is_valid(bad)
    url = path.format(building_id=b.id, version=1)
    _refused(client.request(method.upper(), url, json=bad, headers=admin_headers), 422, field)
    if good is not None:
        assert schema.is_valid(good), list(schema.iter_errors(good))
        response = client.request(method.upper(), url, json=good, headers=admin_headers)
        assert response.status_code in (200, 201, 202), response.text


def test_the_decision_time_and_query_ranges(client, document, make_building, admin_headers) -> None:  # type: ignore[no-untyped-def]
    b = make_building()
    at = _validator(document, _query_schema(document, "/v1/buildings/{building_id}/decision", "at"))
    for bad in ("2024-06-01T00:07:00Z", "2024-06-01T00:00:00+00:07", "2024-06-01T00:00:00"):
        assert not at.is_valid(bad)
        _refused(client.get(b.url("/decision"), params={"at": bad}, headers=admin_headers), 422, "at")
    assert at.is_valid("2024-06-01T15:00:00-07:00")
    assert client.get(b.url("/decision"), params={"at": "2024-06-01T15:00:00-07:00"}, headers=admin_headers).status_code == 200
    limit = _validator(document, _query_schema(document, "/v1/buildings/{building_id}/readings", "limit"))
    assert not limit.is_valid(10_001)
    _refused(client.get(b.url("/readings"), params={"limit": 10_001}, headers=admin_headers), 422, "limit")


def test_a_batch_over_max_items_is_413(client, document, make_building) -> None:  # type: ignore[no-untyped-def]
    b = make_building()
    rows = [reading(T0 + timedelta(minutes=15 * i)) for i in range(10_001)]
    assert not _validator(document, _body_schema(document, "post", "/v1/buildings/{building_id}/readings")).is_valid(
        {"readings": rows})
    _refused(client.post(b.url("/readings"), json={"readings": rows}, headers=b.headers), 413, None)
