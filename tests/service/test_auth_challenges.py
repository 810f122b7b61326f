"""RFC 6750 section 3.1 on every route family: 401 for no or an invalid token, 403 for a valid one without the right.

Five callers per request: no token (401, ``WWW-Authenticate: Bearer realm="modnn"``, no error code), an
unknown token and a building's rotated-away token (401 ``invalid_token``), another building's gateway token
on a building route and a gateway token on an admin operation (403 ``insufficient_scope``). The body
stays the service's error body; the family's own gateway token gets past authentication where the
route allows a gateway.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import pytest

from tests.conftest import T0, readings_series

NO_TOKEN = 'Bearer realm="modnn"'
INVALID_TOKEN = 'Bearer realm="modnn", error="invalid_token"'
INSUFFICIENT_SCOPE = 'Bearer realm="modnn", error="insufficient_scope"'
DAY = {"start": T0.isoformat(), "end": "2024-06-02T00:00:00+00:00"}


@dataclass(frozen=True)
class Call:
    """One request of a family; ``admin_only``: a gateway token is refused (403) even for its own building."""

    method: str
    path: str  # "{b}" is the building id, "{run}" a training run's id
    admin_only: bool
    body: Any = None
    params: dict[str, str] | None = None


FAMILIES: dict[str, list[Call]] = {
    "buildings": [
        Call("POST", "/v1/buildings", True, {"name": "x", "timezone": "UTC"}),
        Call("GET", "/v1/buildings", False),
        Call("GET", "/v1/buildings/{b}", False),
        Call("POST", "/v1/buildings/{b}/gateway-token", True),
    ],
    "readings": [
        Call("GET", "/v1/buildings/{b}/readings", False),
        Call("POST", "/v1/buildings/{b}/readings", False, {"readings": readings_series(2)}),
    ],
    "forecasts": [
        Call("GET", "/v1/buildings/{b}/forecasts", False, params=DAY),
        Call(
            "POST",
            "/v1/buildings/{b}/forecasts",
            False,
            {"issued_at": T0.isoformat(), "points": [{"timestamp": T0.isoformat(), "outdoor_temp_c": 30, "solar_w_m2": 0}]},
        ),
    ],
    "decision": [Call("GET", "/v1/buildings/{b}/decision", False, params={"at": T0.isoformat()})],
    "decisions": [Call("GET", "/v1/buildings/{b}/decisions", False, params=DAY)],
    "models": [
        Call("GET", "/v1/buildings/{b}/models", True),
        Call("GET", "/v1/buildings/{b}/models/1", True),
        Call("GET", "/v1/buildings/{b}/models/1/jacobian", True),
        Call("GET", "/v1/buildings/{b}/models/1/consistency", True),
        Call("GET", "/v1/buildings/{b}/models/1/predictions", True),
        Call("POST", "/v1/buildings/{b}/models/1/promote", True, {"reason": "x"}),
        Call("POST", "/v1/buildings/{b}/rollback", True, {"reason": "x"}),
        Call("GET", "/v1/buildings/{b}/audit", True),
    ],
    "training runs": [
        Call("POST", "/v1/buildings/{b}/training-runs", True, {}),
        Call("GET", "/v1/buildings/{b}/training-runs", True),
        Call("GET", "/v1/buildings/{b}/training-runs/{run}", False),
        Call("GET", "/v1/training-runs/{run}", True),
    ],
    "control settings": [
        Call("GET", "/v1/buildings/{b}/control", True),
        Call("PUT", "/v1/buildings/{b}/control", True, {"peak_price": 4, "reason": "x"}),
    ],
    "dashboard": [
        Call("GET", "/v1/dashboard/buildings", True),
        Call("GET", "/v1/dashboard/buildings/{b}/series", True),
    ],
}


@pytest.fixture
def tokens(client, make_building, admin_headers) -> dict[str, Any]:  # type: ignore[no-untyped-def]
    """Building a with its current and its rotated-away gateway token, building b's token, a run of a."""
    a, b = make_building("a"), make_building("b")
    rotated = client.post(a.url("/gateway-token"), headers=admin_headers)
    assert rotated.status_code == 200, rotated.text
    run = client.post(a.url("/training-runs"), json={}, headers=admin_headers)
    assert run.status_code == 202, run.text
    return {"a": a.id, "own": rotated.json()["gateway_token"], "old": a.token, "other": b.token, "run": run.json()["id"]}


def _send(client, call: Call, tokens: dict[str, Any], token: str | None):  # type: ignore[no-untyped-def]
    headers = {"Authorization": f"Bearer {token}"} if token is not None else {}
    path = call.path.format(b=tokens["a"], run=tokens["run"])
    return client.request(call.method, path, json=call.body, params=call.params, headers=headers)


def _refused(response: Any, status: int, code: str, challenge: str, what: str) -> None:
    assert response.status_code == status, (what, response.text)
    assert response.headers.get("WWW-Authenticate") == challenge, what
    error = response.json()["error"]
    assert error["code"] == code and error["message"] and error["details"] == [], what


@pytest.mark.parametrize("family", list(FAMILIES))
def test_missing_and_invalid_tokens_are_401_and_a_lacking_right_is_403(client, tokens, family) -> None:  # type: ignore[no-untyped-def]
    for call in FAMILIES[family]:
        what = f"{call.method} {call.path}"
        _refused(_send(client, call, tokens, None), 401, "unauthorized", NO_TOKEN, f"{what}, no token")
        unknown = _send(client, call, tokens, "mgw_not-a-real-token")
        _refused(unknown, 401, "invalid_token", INVALID_TOKEN, f"{what}, unknown token")
        old = _send(client, call, tokens, tokens["old"])
        _refused(old, 401, "invalid_token", INVALID_TOKEN, f"{what}, rotated gateway token")
        if "{b}" in call.path or call.admin_only:
            other = _send(client, call, tokens, tokens["other"])
            _refused(other, 403, "forbidden", INSUFFICIENT_SCOPE, f"{what}, another building's gateway token")
        own = _send(client, call, tokens, tokens["own"])
        if call.admin_only:
            _refused(own, 403, "forbidden", INSUFFICIENT_SCOPE, f"{what}, gateway token on an admin operation")
        else:
            assert own.status_code not in (401, 403), (what, own.text)
            assert "WWW-Authenticate" not in own.headers, what


def test_metrics_and_probes_need_no_token(client) -> None:  # type: ignore[no-untyped-def]
    for path in ("/metrics", "/healthz", "/readyz"):
        response = client.get(path, headers={"Authorization": "Bearer mgw_not-a-real-token"})
        assert response.status_code == 200, path


def test_the_openapi_document_states_the_challenges(client) -> None:  # type: ignore[no-untyped-def]
    schema = client.get("/openapi.json").json()
    for status in ("401", "403"):
        response = schema["paths"]["/v1/buildings/{building_id}/readings"]["post"]["responses"][status]
        assert "WWW-Authenticate" in response["headers"]
    assert "invalid_token" in schema["paths"]["/v1/buildings"]["get"]["responses"]["401"]["description"]
