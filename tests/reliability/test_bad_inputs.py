"""The bad-input catalogue (docs/reliability.md): each bad request, its exact answer, and nothing stored changes.

tests/service/test_readings_api.py already proves most rows one by one (naive / off-grid /
far-future timestamps, strings for numbers, unknown fields, ranges, NaN, duplicates, 413s);
tests/service/test_auth.py the token matrix. This file adds the rows they do not cover and
runs the whole catalogue against one building whose stored readings, forecasts and decisions
are compared before and after: every bad request is answered with its documented 4xx and
changes nothing.
"""

from __future__ import annotations

import json
from datetime import timedelta
from typing import Any

import pytest
from sqlalchemy import Engine, select

from service.storage.models import Building, Decision, ForecastPoint, Reading
from tests.conftest import ADMIN_TOKEN, T0, TestClient, reading, readings_series

ROW = json.dumps(reading(T0 + timedelta(days=3)))


def body_with(value_text: str) -> bytes:
    """A one-row batch whose zone_temp_c is this literal JSON text."""
    original = f'"zone_temp_c": {reading(T0 + timedelta(days=3))["zone_temp_c"]}'
    assert original in ROW
    return ('{"readings": [' + ROW.replace(original, f'"zone_temp_c": {value_text}') + "]}").encode()


def row_with(**overrides: Any) -> bytes:
    return json.dumps({"readings": [reading(T0 + timedelta(days=3), **overrides)]}).encode()


# (name, body, expected status, expected code, (field, reason) of the first detail or None)
BODIES: list[tuple[str, bytes, int, str, tuple[str | None, str] | None]] = [
    ("NaN literal", body_with("NaN"), 422, "validation_error", ("zone_temp_c", "Input should be a finite number")),
    ("Infinity literal", body_with("Infinity"), 422, "validation_error", ("zone_temp_c", "Input should be a finite number")),
    ("-Infinity literal", body_with("-Infinity"), 422, "validation_error", ("zone_temp_c", "Input should be a finite number")),
    ("1e999 (overflows to inf)", body_with("1e999"), 422, "validation_error", ("zone_temp_c", "Input should be a finite number")),
    ("integer of 5000 digits", body_with("1" + "0" * 5000), 422, "validation_error", (None, "invalid JSON: Exceeds the limit (4300 digits) for integer string conversion: value has 5001 digits; use sys.set_int_max_str_digits() to increase the limit")),
    ("string for a number", row_with(zone_temp_c="21.5"), 422, "validation_error", ("zone_temp_c", "Input should be a valid number")),
    ("negative airflow", row_with(supply_airflow_m3s=-0.01), 422, "validation_error", ("supply_airflow_m3s", "Input should be greater than or equal to 0")),
    ("occupancy above 1", row_with(occupancy=1.5), 422, "validation_error", ("occupancy", "Input should be less than or equal to 1")),
    ("occupancy below 0", row_with(occupancy=-0.1), 422, "validation_error", ("occupancy", "Input should be greater than or equal to 0")),
    ("naive timestamp", row_with(timestamp="2024-06-04T00:15:00"), 422, "validation_error", ("timestamp", "Input should have timezone info")),
    ("off the 15-minute grid", row_with(timestamp="2024-06-04T00:07:00Z"), 422, "validation_error", ("timestamp", "timestamp must be on the 15-minute grid (minute 00/15/30/45, zero seconds)")),
    ("far future", row_with(timestamp="2999-01-01T00:00:00Z"), 422, "validation_error", ("timestamp", "timestamp is too far in the future")),
    ("UTC conversion overflows", row_with(timestamp="0001-01-01T00:00:00+01:00"), 422, "validation_error", ("timestamp", "must lie between 1900-01-01 and 9000-01-01 UTC")),
    ("year 9999", row_with(timestamp="9999-12-31T23:45:00-01:00"), 422, "validation_error", ("timestamp", "must lie between 1900-01-01 and 9000-01-01 UTC")),
    ("unknown field", row_with(co2_ppm=600), 422, "validation_error", ("co2_ppm", "unknown field")),
    ("unknown top-level field", b'{"readings": [], "building": "x"}', 422, "validation_error", ("building", "unknown field")),
    ("duplicate rows in a batch", json.dumps({"readings": [reading(T0 + timedelta(days=3))] * 2}).encode(), 422, "validation_error", ("timestamp", "duplicate timestamp in batch (same as row 0)")),
    ("not JSON", b'{"readings": [', 422, "validation_error", (None, "invalid JSON: Expecting value at position 14")),
    ("not UTF-8", b'{"readings": ["\xff"]}', 422, "validation_error", (None, "invalid JSON: the body is not UTF-8 text (invalid start byte at byte 15)")),
    ("nested 100000 deep", b"[" * 100_000 + b"]" * 100_000, 422, "validation_error", (None, "invalid JSON: nested too deeply")),
    ("empty body", b"", 422, "validation_error", (None, "field required")),
    ("a list, not an object", b"[]", 422, "validation_error", (None, "Input should be a valid dictionary or object to extract fields from")),
]


def snapshot(engine: Engine) -> dict[str, list[tuple[Any, ...]]]:
    """Everything a bad request could change: readings, forecasts, decisions, buildings."""
    with engine.connect() as conn:
        return {
            model.__tablename__: [tuple(r) for r in conn.execute(select(model).order_by(*model.__table__.primary_key.columns))]
            for model in (Reading, ForecastPoint, Decision, Building)
        }


@pytest.fixture
def stored_day(client: TestClient, make_building: Any) -> Any:
    """A building with a day of readings, a forecast and a served decision."""
    b = make_building()
    assert client.post(b.url("/readings"), json={"readings": readings_series(96)}, headers=b.headers).status_code == 200
    forecast = {"issued_at": T0.isoformat(), "points": [{"timestamp": (T0 + timedelta(days=1)).isoformat(), "outdoor_temp_c": 30.0, "solar_w_m2": 0.0}]}
    assert client.post(b.url("/forecasts"), json=forecast, headers=b.headers).status_code == 200
    assert client.get(b.url("/decision"), params={"at": (T0 + timedelta(days=1)).isoformat()}, headers=b.headers).status_code == 200
    assert client.app.state.recorder.flush()  # its record written (behind the answer)
    return b


@pytest.mark.parametrize(("name", "body", "status", "code", "detail"), BODIES, ids=[b[0] for b in BODIES])
def test_bad_body_is_answered_and_changes_nothing(
    client: TestClient, stored_day: Any, engine: Engine, name: str, body: bytes, status: int, code: str,
    detail: tuple[str | None, str] | None,
) -> None:
    before = snapshot(engine)
    response = client.post(stored_day.url("/readings"), content=body,
                           headers={**stored_day.headers, "Content-Type": "application/json"})
    assert response.status_code == status, response.text
    error = response.json()["error"]
    assert error["code"] == code
    if detail is not None:
        assert (error["details"][0]["field"], error["details"][0]["reason"]) == detail
    assert snapshot(engine) == before


def test_tokens_and_buildings(client: TestClient, make_building: Any, stored_day: Any, engine: Engine) -> None:
    other = make_building("other")
    before = snapshot(engine)
    rows = {"readings": [reading(T0, zone_temp_c=35.0)]}  # would change a stored row
    cases = [
        ("no token", stored_day.url("/readings"), {}, 401, "unauthorized"),
        ("wrong token", stored_day.url("/readings"), {"Authorization": "Bearer mgw_wrong"}, 401, "invalid_token"),
        ("another building's token", stored_day.url("/readings"), other.headers, 403, "forbidden"),
        ("a gateway on an unknown building", "/v1/buildings/nope/readings", stored_day.headers, 403, "forbidden"),
        ("the admin on an unknown building", "/v1/buildings/nope/readings", {"Authorization": f"Bearer {ADMIN_TOKEN}"}, 404, "not_found"),
        ("Basic instead of Bearer", stored_day.url("/readings"), {"Authorization": f"Basic {stored_day.token}"}, 401, "unauthorized"),
    ]
    for name, url, headers, status, code in cases:
        response = client.post(url, json=rows, headers=headers)
        assert (response.status_code, response.json()["error"]["code"]) == (status, code), name
    # The gateway token may not decide for another building either.
    response = client.get(other.url("/decision"), params={"at": T0.isoformat()}, headers=stored_day.headers)
    assert response.status_code == 403
    assert snapshot(engine) == before


def test_huge_batches(client: TestClient, stored_day: Any, engine: Engine) -> None:
    """The default limit: 10,000 rows are one transaction; 10,001 are refused before validation."""
    before = snapshot(engine)
    too_many = readings_series(10_001, start=T0 + timedelta(days=30))
    response = client.post(stored_day.url("/readings"), json={"readings": too_many}, headers=stored_day.headers)
    assert response.status_code == 413
    assert response.json()["error"]["message"] == "batch has 10001 readings; at most 10000 per request (MODNN_MAX_BATCH_ROWS)"
    assert snapshot(engine) == before
    response = client.post(stored_day.url("/readings"), json={"readings": too_many[:10_000]}, headers=stored_day.headers)
    assert response.status_code == 200 and response.json()["inserted"] == 10_000
    again = client.post(stored_day.url("/readings"), json={"readings": too_many[:10_000]}, headers=stored_day.headers)
    assert again.json()["unchanged"] == 10_000  # duplicates across batches: a no-op


def test_bad_decision_times(client: TestClient, stored_day: Any, engine: Engine) -> None:
    before = snapshot(engine)
    for at, field in [("2024-06-02T00:00:00", "at"), ("2024-06-02T00:05:00Z", "at"), ("9999-12-31T23:45:00Z", "at"),
                      ("not a time", "at")]:
        response = client.get(stored_day.url("/decision"), params={"at": at}, headers=stored_day.headers)
        assert response.status_code == 422, (at, response.text)
        assert response.json()["error"]["details"][0]["field"] == field
    assert snapshot(engine) == before
