"""POST /v1/buildings/{id}/gateway-token: the admin issues a new gateway token; the old one is refused."""

from __future__ import annotations

from datetime import timedelta

from tests.conftest import T0, readings_series


def test_rotation_replaces_the_token_and_keeps_the_data(client, make_building, admin_headers) -> None:  # type: ignore[no-untyped-def]
    b = make_building()
    rows = readings_series(4, start=T0 + timedelta(minutes=15))
    assert client.post(b.url("/readings"), json={"readings": rows}, headers=b.headers).status_code == 200
    r = client.post(b.url("/gateway-token"), headers=admin_headers)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["building_id"] == b.id and body["gateway_token"].startswith("mgw_")
    new = {"Authorization": f"Bearer {body['gateway_token']}"}
    assert body["gateway_token"] != b.headers["Authorization"].removeprefix("Bearer ")
    old = client.get(b.url(""), headers=b.headers)
    assert old.status_code == 401 and old.json()["error"]["code"] == "invalid_token"
    assert old.headers["WWW-Authenticate"] == 'Bearer realm="modnn", error="invalid_token"'
    got = client.get(b.url("/readings"), params={"start": T0.isoformat(), "end": (T0 + timedelta(hours=2)).isoformat()},
                     headers=new)
    assert got.status_code == 200 and len(got.json()["readings"]) == 4  # nothing lost with the old token
    # rotating again retires the second token too
    third = client.post(b.url("/gateway-token"), headers=admin_headers).json()["gateway_token"]
    assert client.get(b.url(""), headers=new).status_code == 401
    assert client.get(b.url(""), headers={"Authorization": f"Bearer {third}"}).status_code == 200


def test_rotation_is_admin_only_and_names_unknown_buildings(client, make_building, admin_headers) -> None:  # type: ignore[no-untyped-def]
    b = make_building()
    assert client.post(b.url("/gateway-token"), headers=b.headers).status_code == 403  # its own gateway
    assert client.post(b.url("/gateway-token")).status_code == 401
    assert client.get(b.url(""), headers=b.headers).status_code == 200  # a refused attempt changes nothing
    missing = client.post("/v1/buildings/00000000-0000-0000-0000-000000000000/gateway-token", headers=admin_headers)
    assert missing.status_code == 404 and missing.json()["error"]["code"] == "not_found"
