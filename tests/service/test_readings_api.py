"""Readings over HTTP: every bad input has its documented 4xx and writes nothing; ingestion is idempotent."""

from __future__ import annotations

import json
import random
from datetime import UTC, datetime, timedelta
from typing import Any

import pytest
from sqlalchemy import Engine, select

from service.storage.models import Reading
from tests.conftest import T0, reading, readings_series


def stored(engine: Engine, building_id: str) -> list[tuple[Any, ...]]:
    with engine.connect() as conn:
        rows = conn.execute(
            select(
                Reading.ts,
                Reading.zone_temp_c,
                Reading.outdoor_temp_c,
                Reading.solar_w_m2,
                Reading.occupancy,
                Reading.hvac_power_w,
                Reading.supply_airflow_m3s,
            )
            .where(Reading.building_id == building_id)
            .order_by(Reading.ts)
        ).all()
    return [tuple(r) for r in rows]


@pytest.fixture
def building(make_building):  # type: ignore[no-untyped-def]
    return make_building()


def post(client, building, rows: list[dict[str, Any]]):  # type: ignore[no-untyped-def]
    return client.post(building.url("/readings"), json={"readings": rows}, headers=building.headers)


def test_post_then_repeat_changes_nothing(client, building, engine: Engine) -> None:  # type: ignore[no-untyped-def]
    rows = readings_series(96)
    first = post(client, building, rows)
    assert first.status_code == 200
    assert first.json() == {"inserted": 96, "updated": 0, "unchanged": 0, "training_run": None}
    before = stored(engine, building.id)
    second = post(client, building, rows)
    assert second.json() == {"inserted": 0, "updated": 0, "unchanged": 96, "training_run": None}
    assert stored(engine, building.id) == before


def test_changed_and_new_rows_are_counted(client, building, engine: Engine) -> None:  # type: ignore[no-untyped-def]
    rows = readings_series(4)
    post(client, building, rows)
    batch = [dict(rows[0], zone_temp_c=30.5), rows[1], reading(T0 + timedelta(hours=5))]
    assert post(client, building, batch).json() == {
        "inserted": 1,
        "updated": 1,
        "unchanged": 1,
        "training_run": None,
    }
    assert stored(engine, building.id)[0][1] == 30.5


def test_out_of_order_batches_end_in_the_same_table(client, make_building, engine: Engine) -> None:  # type: ignore[no-untyped-def]
    in_order, shuffled = make_building("a"), make_building("b")
    rows = readings_series(200)
    for i in range(0, 200, 50):
        assert post(client, in_order, rows[i : i + 50]).status_code == 200
    mixed = rows[:]
    random.Random(7).shuffle(mixed)
    for i in (150, 50, 100, 0):  # late data last
        assert post(client, shuffled, mixed[i : i + 50]).status_code == 200
    assert stored(engine, in_order.id) == stored(engine, shuffled.id)
    assert len(stored(engine, in_order.id)) == 200


def test_any_offset_is_accepted_and_returned_in_utc(client, building) -> None:  # type: ignore[no-untyped-def]
    post(client, building, [reading(T0, timestamp="2024-05-31T17:00:00-07:00")])
    got = client.get(building.url("/readings"), headers=building.headers).json()
    assert got["readings"][0]["timestamp"] == "2024-06-01T00:00:00Z"


BAD_ROWS = [
    # (what, row overrides, field, reason)
    ("naive timestamp", {"timestamp": "2024-06-01T00:15:00"}, "timestamp", "Input should have timezone info"),
    ("unparseable timestamp", {"timestamp": "yesterday"}, "timestamp", None),
    (
        "numeric timestamp",
        {"timestamp": 1717200900},
        "timestamp",
        "must be an ISO 8601 string with a UTC offset, e.g. 2024-06-01T15:00:00-07:00",
    ),
    (
        "off grid",
        {"timestamp": "2024-06-01T00:20:00Z"},
        "timestamp",
        "timestamp must be on the 15-minute grid (minute 00/15/30/45, zero seconds)",
    ),
    (
        "seconds",
        {"timestamp": "2024-06-01T00:15:30Z"},
        "timestamp",
        "timestamp must be on the 15-minute grid (minute 00/15/30/45, zero seconds)",
    ),
    ("far future", {"timestamp": "2999-01-01T00:00:00Z"}, "timestamp", "timestamp is too far in the future"),
    ("zone too hot", {"zone_temp_c": 60.5}, "zone_temp_c", "Input should be less than or equal to 60"),
    ("zone too cold", {"zone_temp_c": -31}, "zone_temp_c", "Input should be greater than or equal to -30"),
    ("outdoor", {"outdoor_temp_c": 61}, "outdoor_temp_c", "Input should be less than or equal to 60"),
    ("negative solar", {"solar_w_m2": -0.1}, "solar_w_m2", "Input should be greater than or equal to 0"),
    ("occupancy", {"occupancy": 1.01}, "occupancy", "Input should be less than or equal to 1"),
    ("power", {"hvac_power_w": -100_001}, "hvac_power_w", "Input should be greater than or equal to -100000"),
    (
        "airflow",
        {"supply_airflow_m3s": -0.01},
        "supply_airflow_m3s",
        "Input should be greater than or equal to 0",
    ),
    ("string number", {"zone_temp_c": "21.5"}, "zone_temp_c", "Input should be a valid number"),
    ("boolean", {"occupancy": True}, "occupancy", "Input should be a valid number"),
    ("null", {"solar_w_m2": None}, "solar_w_m2", "Input should be a valid number"),
    ("unknown field", {"co2_ppm": 600}, "co2_ppm", "unknown field"),
]


@pytest.mark.parametrize(("what", "overrides", "field", "reason"), BAD_ROWS, ids=[b[0] for b in BAD_ROWS])
def test_bad_row_is_422_with_row_field_reason_and_writes_nothing(  # type: ignore[no-untyped-def]
    client, building, engine: Engine, what: str, overrides: dict[str, Any], field: str, reason: str | None
) -> None:
    post(client, building, readings_series(2, start=T0 - timedelta(days=1)))
    before = stored(engine, building.id)
    rows = readings_series(5)
    rows[3] = {**rows[3], **overrides}
    response = post(client, building, rows)
    assert response.status_code == 422, response.text
    error = response.json()["error"]
    assert error["code"] == "validation_error"
    assert "nothing was written" in error["message"]
    assert len(error["details"]) == 1
    detail = error["details"][0]
    assert (detail["row"], detail["field"]) == (3, field)
    if reason is not None:
        assert detail["reason"] == reason
    assert stored(engine, building.id) == before


def test_missing_field(client, building, engine: Engine) -> None:  # type: ignore[no-untyped-def]
    rows = readings_series(2)
    del rows[1]["hvac_power_w"]
    response = post(client, building, rows)
    assert response.status_code == 422
    assert response.json()["error"]["details"] == [
        {"row": 1, "field": "hvac_power_w", "reason": "field required"}
    ]
    assert stored(engine, building.id) == []


def test_non_finite_values_are_rejected(client, building, engine: Engine) -> None:  # type: ignore[no-untyped-def]
    # Python's json (and some gateways) write NaN/Infinity; they are not numbers to us.
    rows = readings_series(2)
    body = json.dumps({"readings": rows}).replace('"zone_temp_c": 22.1', '"zone_temp_c": NaN')
    assert "NaN" in body
    response = client.post(
        building.url("/readings"),
        content=body,
        headers={**building.headers, "Content-Type": "application/json"},
    )
    assert response.status_code == 422
    assert response.json()["error"]["details"] == [
        {"row": 1, "field": "zone_temp_c", "reason": "Input should be a finite number"}
    ]
    assert stored(engine, building.id) == []


def test_duplicate_timestamps_in_one_batch_are_rejected(client, building, engine: Engine) -> None:  # type: ignore[no-untyped-def]
    rows = readings_series(3)
    rows.append(
        dict(rows[1], zone_temp_c=30.0, timestamp="2024-05-31T17:15:00-07:00")
    )  # same instant as row 1
    response = post(client, building, rows)
    assert response.status_code == 422
    assert response.json()["error"]["details"] == [
        {"row": 3, "field": "timestamp", "reason": "duplicate timestamp in batch (same as row 1)"}
    ]
    assert stored(engine, building.id) == []


def test_every_bad_row_is_listed(client, building) -> None:  # type: ignore[no-untyped-def]
    rows = readings_series(6)
    rows[1]["occupancy"] = 2
    rows[4]["solar_w_m2"] = -5
    details = post(client, building, rows).json()["error"]["details"]
    assert [(d["row"], d["field"]) for d in details] == [(1, "occupancy"), (4, "solar_w_m2")]


@pytest.mark.parametrize(
    ("body", "field"),
    [({}, "readings"), ({"readings": "x"}, "readings"), ({"readings": [], "extra": 1}, "extra"), ([], None)],
)
def test_malformed_batch_envelope(client, building, body: Any, field: str | None) -> None:  # type: ignore[no-untyped-def]
    response = client.post(building.url("/readings"), json=body, headers=building.headers)
    assert response.status_code == 422
    assert response.json()["error"]["code"] == "validation_error"
    assert response.json()["error"]["details"][0]["field"] == field


def test_invalid_json_is_422(client, building) -> None:  # type: ignore[no-untyped-def]
    response = client.post(
        building.url("/readings"),
        content=b'{"readings": [',
        headers={**building.headers, "Content-Type": "application/json"},
    )
    assert response.status_code == 422
    detail = response.json()["error"]["details"][0]
    assert detail["row"] is None and detail["reason"].startswith("invalid JSON")


def test_empty_batch_is_a_no_op(client, building) -> None:  # type: ignore[no-untyped-def]
    assert post(client, building, []).json() == {
        "inserted": 0,
        "updated": 0,
        "unchanged": 0,
        "training_run": None,
    }


def test_too_many_rows_is_413_and_writes_nothing(settings_factory, engine: Engine, admin_headers) -> None:  # type: ignore[no-untyped-def]
    from service.api.app import create_app
    from tests.conftest import TestClient

    app = create_app(settings_factory(max_batch_rows=10), engine=engine)
    with TestClient(app) as client:
        b = client.post("/v1/buildings", json={"name": "b", "timezone": "UTC"}, headers=admin_headers).json()
        headers = {"Authorization": f"Bearer {b['gateway_token']}"}
        rows = readings_series(11)
        rows[5]["zone_temp_c"] = 999  # a bad row too: the size limit answers first
        response = client.post(f"/v1/buildings/{b['id']}/readings", json={"readings": rows}, headers=headers)
        assert response.status_code == 413
        assert response.json() == {
            "error": {
                "code": "payload_too_large",
                "message": "batch has 11 readings; at most 10 per request (MODNN_MAX_BATCH_ROWS)",
                "details": [],
            }
        }
        ok = client.post(
            f"/v1/buildings/{b['id']}/readings", json={"readings": readings_series(10)}, headers=headers
        )
        assert ok.status_code == 200
        assert len(stored(engine, b["id"])) == 10


def test_max_past_days_rejects_old_readings_when_set(  # type: ignore[no-untyped-def]
    client, settings_factory, engine: Engine, admin_headers
) -> None:
    from service.api.app import create_app
    from tests.conftest import TestClient

    now = datetime.now(UTC)
    recent = datetime.fromtimestamp(int(now.timestamp()) // 900 * 900 - 86400, UTC)  # on the grid, a day ago
    rows = [
        reading(recent),
        reading(recent - timedelta(days=401)),
        dict(reading(T0), timestamp="1970-01-01T00:00:00Z"),
    ]
    app = create_app(settings_factory(max_past_days=400), engine=engine)
    with TestClient(app) as limited:
        b = limited.post("/v1/buildings", json={"name": "b", "timezone": "UTC"}, headers=admin_headers).json()
        headers = {"Authorization": f"Bearer {b['gateway_token']}"}
        url = f"/v1/buildings/{b['id']}/readings"
        response = limited.post(url, json={"readings": rows}, headers=headers)
        assert response.status_code == 422
        reason = "timestamp is more than 400 days before the server time (MODNN_MAX_PAST_DAYS)"
        assert response.json() == {
            "error": {
                "code": "validation_error",
                "message": "2 invalid row(s) in batch; nothing was written",
                "details": [
                    {"row": 1, "field": "timestamp", "reason": reason},
                    {"row": 2, "field": "timestamp", "reason": reason},
                ],
            }
        }
        assert stored(engine, b["id"]) == []
        assert limited.post(url, json={"readings": rows[:1]}, headers=headers).status_code == 200
    # The default (0, off): the same batch is accepted, 1970 included.
    default = client.post("/v1/buildings", json={"name": "d", "timezone": "UTC"}, headers=admin_headers).json()
    response = client.post(
        f"/v1/buildings/{default['id']}/readings",
        json={"readings": rows},
        headers={"Authorization": f"Bearer {default['gateway_token']}"},
    )
    assert response.status_code == 200 and response.json()["inserted"] == 3


def test_body_over_byte_limit_is_413(settings_factory, engine: Engine, admin_headers) -> None:  # type: ignore[no-untyped-def]
    from service.api.app import create_app
    from tests.conftest import TestClient

    app = create_app(settings_factory(max_body_bytes=2000), engine=engine)
    with TestClient(app) as client:
        b = client.post("/v1/buildings", json={"name": "b", "timezone": "UTC"}, headers=admin_headers).json()
        headers = {"Authorization": f"Bearer {b['gateway_token']}"}
        response = client.post(
            f"/v1/buildings/{b['id']}/readings", json={"readings": readings_series(50)}, headers=headers
        )
        assert response.status_code == 413
        assert response.json()["error"]["code"] == "payload_too_large"

        def chunks():  # no Content-Length: the limit is counted as the body streams in
            payload = json.dumps({"readings": readings_series(50)}).encode()
            for i in range(0, len(payload), 500):
                yield payload[i : i + 500]

        response = client.post(
            f"/v1/buildings/{b['id']}/readings",
            content=chunks(),
            headers={**headers, "Content-Type": "application/json"},
        )
        assert response.status_code == 413
        assert response.json()["error"]["code"] == "payload_too_large"
        assert stored(engine, b["id"]) == []


def test_database_failure_is_503_and_writes_nothing(client, building, engine: Engine, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    from sqlalchemy.exc import OperationalError

    from service.storage import bulk

    post(client, building, readings_series(3))
    before = stored(engine, building.id)

    def failing_update(*args, **kwargs):  # type: ignore[no-untyped-def]
        # The UPDATE runs after the INSERT of the batch's new rows: the connection dies in between.
        raise OperationalError("UPDATE readings", {}, Exception("server closed the connection"))

    monkeypatch.setattr(bulk, "update_rows", failing_update)
    rows = [dict(readings_series(1)[0], zone_temp_c=29.0)] + readings_series(5, start=T0 + timedelta(days=2))
    response = post(client, building, rows)
    monkeypatch.undo()
    assert response.status_code == 503
    assert response.headers["Retry-After"] == "5"
    assert response.json() == {
        "error": {
            "code": "database_unavailable",
            "message": "the database is unavailable or did not confirm the write, so the batch may or may not "
            "be stored; retrying the same request is safe (readings ingestion is idempotent)",
            "details": [],
        }
    }
    assert stored(engine, building.id) == before


def test_get_readings_range_order_and_pages(client, building) -> None:  # type: ignore[no-untyped-def]
    rows = readings_series(30)
    post(client, building, rows[::-1])
    url = building.url("/readings")
    start, end = (T0 + timedelta(hours=1)).isoformat(), (T0 + timedelta(hours=3)).isoformat()
    got = client.get(url, params={"start": start, "end": end}, headers=building.headers).json()
    assert [r["timestamp"] for r in got["readings"]] == [
        (T0 + timedelta(minutes=15 * i)).strftime("%Y-%m-%dT%H:%M:%SZ") for i in range(4, 12)
    ]
    assert got["readings"][0] == {**rows[4], "timestamp": got["readings"][0]["timestamp"]}
    pages, params = [], {"limit": 8}
    while True:
        page = client.get(url, params=params, headers=building.headers).json()
        pages.append(page["readings"])
        if page["next_start"] is None:
            break
        params = {"limit": 8, "start": page["next_start"]}
    assert [len(p) for p in pages] == [8, 8, 8, 6]
    assert sum(len(p) for p in pages) == 30


@pytest.mark.parametrize(
    ("params", "field"),
    [
        ({"start": "2024-06-01T00:00:00"}, "start"),
        ({"limit": 0}, "limit"),
        ({"limit": 10_001}, "limit"),
        ({"start": "2024-06-02T00:00:00Z", "end": "2024-06-01T00:00:00Z"}, "start"),
    ],
)
def test_get_readings_bad_query(client, building, params: dict[str, Any], field: str) -> None:  # type: ignore[no-untyped-def]
    response = client.get(building.url("/readings"), params=params, headers=building.headers)
    assert response.status_code == 422
    assert response.json()["error"]["details"][0]["field"] == field


def test_readings_of_unknown_building_is_404_for_admin(client, admin_headers) -> None:  # type: ignore[no-untyped-def]
    response = client.post(
        "/v1/buildings/nope/readings", json={"readings": readings_series(1)}, headers=admin_headers
    )
    assert response.status_code == 404
    assert response.json() == {
        "error": {"code": "not_found", "message": "building 'nope' not found", "details": []}
    }


def test_ingested_counter(client, building, app) -> None:  # type: ignore[no-untyped-def]
    rows = readings_series(5)
    post(client, building, rows)
    post(client, building, rows[:2] + [dict(rows[2], occupancy=0.0)])
    counter = app.state.metrics.readings_ingested
    assert (
        counter.value(result="inserted"),
        counter.value(result="updated"),
        counter.value(result="unchanged"),
    ) == (5, 1, 2)


def test_timestamps_of_now_are_accepted(client, building) -> None:  # type: ignore[no-untyped-def]
    now = datetime.now(UTC).replace(second=0, microsecond=0)
    now = now - timedelta(minutes=now.minute % 15)
    assert post(client, building, [reading(now), reading(now + timedelta(hours=23))]).status_code == 200
