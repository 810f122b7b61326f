"""Auth matrix: who may do what. 401 without a token or with an unknown one, 403 with a valid token
that lacks the right (RFC 6750 section 3.1)."""

from __future__ import annotations

import pytest

from tests.conftest import T0, readings_series

FORECAST = {
    "issued_at": T0.isoformat(),
    "points": [{"timestamp": T0.isoformat(), "outdoor_temp_c": 30, "solar_w_m2": 0}],
}


def requests_on(building_id: str) -> list[tuple[str, str, dict | None]]:
    base = f"/v1/buildings/{building_id}"
    return [
        ("GET", base, None),
        ("GET", f"{base}/readings", None),
        ("POST", f"{base}/readings", {"readings": readings_series(2)}),
        ("GET", f"{base}/forecasts?start=2024-06-01T00:00:00Z&end=2024-06-02T00:00:00Z", None),
        ("POST", f"{base}/forecasts", FORECAST),
    ]


def test_gateway_a_cannot_read_or_write_building_b(client, make_building) -> None:  # type: ignore[no-untyped-def]
    a, b = make_building("a"), make_building("b")
    for method, url, body in requests_on(b.id):
        response = client.request(method, url, json=body, headers=a.headers)
        assert response.status_code == 403, (method, url)
        assert response.json() == {
            "error": {
                "code": "forbidden",
                "message": "this token does not grant access to this building",
                "details": [],
            }
        }
    for method, url, body in requests_on(a.id):
        assert client.request(method, url, json=body, headers=a.headers).status_code == 200, (method, url)
    assert client.get(b.url("/readings"), headers=b.headers).json()["readings"] == []


def test_gateway_cannot_probe_other_building_ids(client, make_building) -> None:  # type: ignore[no-untyped-def]
    a = make_building("a")
    assert client.get("/v1/buildings/does-not-exist", headers=a.headers).status_code == 403


def test_admin_may_use_any_building(client, make_building, admin_headers) -> None:  # type: ignore[no-untyped-def]
    a = make_building("a")
    for method, url, body in requests_on(a.id):
        assert client.request(method, url, json=body, headers=admin_headers).status_code == 200, (method, url)


def test_gateway_cannot_create_buildings(client, make_building) -> None:  # type: ignore[no-untyped-def]
    a = make_building("a")
    response = client.post("/v1/buildings", json={"name": "x", "timezone": "UTC"}, headers=a.headers)
    assert response.status_code == 403
    assert response.json() == {
        "error": {"code": "forbidden", "message": "this operation needs the admin token", "details": []}
    }


@pytest.mark.parametrize(
    "headers", [{}, {"Authorization": "Basic dXNlcjpwYXNz"}, {"Authorization": "Bearer"}]
)
def test_no_bearer_token_is_401(client, make_building, headers) -> None:  # type: ignore[no-untyped-def]
    a = make_building("a")
    for method, url, body in [
        ("POST", "/v1/buildings", {"name": "x", "timezone": "UTC"}),
        ("GET", "/v1/buildings", None),
        *requests_on(a.id),
    ]:
        response = client.request(method, url, json=body, headers=headers)
        assert response.status_code == 401, (method, url)
        assert response.headers["WWW-Authenticate"] == 'Bearer realm="modnn"'  # no error code (RFC 6750 3.1)
        assert response.json()["error"]["code"] == "unauthorized"


def test_unknown_token_is_401_invalid_token(client, make_building) -> None:  # type: ignore[no-untyped-def]
    a = make_building("a")
    wrong = {"Authorization": "Bearer mgw_not-a-real-token"}
    for method, url, body in [
        ("POST", "/v1/buildings", {"name": "x", "timezone": "UTC"}),
        *requests_on(a.id),
    ]:
        response = client.request(method, url, json=body, headers=wrong)
        assert response.status_code == 401, (method, url)
        assert response.headers["WWW-Authenticate"] == 'Bearer realm="modnn", error="invalid_token"'
        assert response.json() == {
            "error": {"code": "invalid_token", "message": "unknown or revoked token", "details": []}
        }


def test_auth_is_checked_before_the_body(client, make_building) -> None:  # type: ignore[no-untyped-def]
    a, b = make_building("a"), make_building("b")
    response = client.post(b.url("/readings"), json={"readings": "garbage"}, headers=a.headers)
    assert response.status_code == 403
    assert client.post(b.url("/readings"), json={"readings": "garbage"}).status_code == 401
