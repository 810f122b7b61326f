"""Buildings over HTTP: creation with defaults and validation, the token shown once, lookup."""

from __future__ import annotations

from typing import Any

import pytest
from sqlalchemy import Engine, select

from service.domain.security import hash_token
from service.storage.models import Building


def test_create_with_defaults(client, admin_headers, engine: Engine) -> None:  # type: ignore[no-untyped-def]
    response = client.post(
        "/v1/buildings", json={"name": " Denver house ", "timezone": "America/Denver"}, headers=admin_headers
    )
    assert response.status_code == 201
    body = response.json()
    assert body["name"] == "Denver house"
    assert body["comfort"] == {
        "occupied_lower_c": 18.0,
        "occupied_upper_c": 24.0,
        "unoccupied_lower_c": 18.0,
        "unoccupied_upper_c": 32.0,
    }
    assert body["hvac"] == {"supply_air_temp_c": 13.0, "airflow_min_m3s": 0.0, "airflow_max_m3s": 0.16}
    assert body["peak"] == {"start": "15:00", "end": "18:00"}
    assert body["created_at"].endswith("Z")
    token = body["gateway_token"]
    assert len(token) > 40
    with engine.connect() as conn:
        stored_hash = conn.execute(
            select(Building.gateway_token_hash).where(Building.id == body["id"])
        ).scalar_one()
    assert stored_hash == hash_token(token) and token not in stored_hash  # only the hash is kept


def test_create_with_settings_and_read_back(client, admin_headers) -> None:  # type: ignore[no-untyped-def]
    spec = {
        "name": "testbed",
        "timezone": "Etc/GMT+7",
        "comfort": {"occupied_upper_c": 25, "unoccupied_upper_c": 30, "occupied_lower_c": 20},
        "hvac": {"supply_air_temp_c": 12, "airflow_min_m3s": 0, "airflow_max_m3s": 0.2},
        "peak": {"start": "14:00", "end": "19:30"},
    }
    created = client.post("/v1/buildings", json=spec, headers=admin_headers).json()
    got = client.get(f"/v1/buildings/{created['id']}", headers=admin_headers)
    assert got.status_code == 200
    body = got.json()
    assert "gateway_token" not in body  # shown once, at creation
    assert body["comfort"]["occupied_upper_c"] == 25 and body["comfort"]["unoccupied_lower_c"] == 18
    assert body["hvac"]["airflow_max_m3s"] == 0.2
    assert body["peak"] == {"start": "14:00", "end": "19:30"}
    assert {k: v for k, v in created.items() if k != "gateway_token"} == body


@pytest.mark.parametrize(
    ("patch", "field", "reason"),
    [
        ({"timezone": "Mars/Olympus"}, "timezone", "unknown IANA time zone 'Mars/Olympus'"),
        ({"timezone": "../../etc/passwd"}, "timezone", None),
        ({"name": ""}, "name", None),
        (
            {"comfort": {"occupied_lower_c": 25, "occupied_upper_c": 24}},
            "comfort",
            "occupied_lower_c must be below occupied_upper_c",
        ),
        (
            {"hvac": {"airflow_min_m3s": 0.2, "airflow_max_m3s": 0.16}},
            "hvac",
            "airflow_min_m3s must be below airflow_max_m3s",
        ),
        ({"hvac": {"airflow_max_m3s": -1}}, "hvac.airflow_max_m3s", None),
        (
            {"peak": {"start": "18:00", "end": "15:00"}},
            "peak",
            "start must be before end (the window cannot wrap midnight)",
        ),
        ({"peak": {"start": "25:00"}}, "peak.start", None),
        ({"colour": "red"}, "colour", "unknown field"),
    ],
)
def test_create_validation(
    client, admin_headers, patch: dict[str, Any], field: str, reason: str | None
) -> None:  # type: ignore[no-untyped-def]
    response = client.post(
        "/v1/buildings", json={"name": "b", "timezone": "UTC", **patch}, headers=admin_headers
    )
    assert response.status_code == 422, response.text
    detail = response.json()["error"]["details"][0]
    assert detail["field"] == field and detail["row"] is None
    if reason is not None:
        assert detail["reason"] == reason


def test_list_admin_sees_all_gateway_sees_its_own(client, admin_headers, make_building) -> None:  # type: ignore[no-untyped-def]
    a, b = make_building("a"), make_building("b")
    everything = client.get("/v1/buildings", headers=admin_headers).json()["buildings"]
    assert [x["id"] for x in everything] == [a.id, b.id]
    own = client.get("/v1/buildings", headers=a.headers).json()["buildings"]
    assert [x["id"] for x in own] == [a.id]
    assert (
        client.get("/v1/buildings", params={"limit": 1, "offset": 1}, headers=admin_headers).json()[
            "buildings"
        ][0]["id"]
        == b.id
    )


def test_unknown_building_is_404(client, admin_headers) -> None:  # type: ignore[no-untyped-def]
    response = client.get("/v1/buildings/does-not-exist", headers=admin_headers)
    assert response.status_code == 404
    assert response.json() == {
        "error": {"code": "not_found", "message": "building 'does-not-exist' not found", "details": []}
    }
