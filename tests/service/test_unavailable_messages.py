"""The 503 ``database_unavailable`` message tells the truth per endpoint: a write the database did
not confirm may have landed (a lost commit acknowledgement), so each write says what a retry does."""

from __future__ import annotations

from typing import Any

import pytest
from sqlalchemy.exc import OperationalError

from service.api.errors import UNAVAILABLE_READ_MESSAGE, UNAVAILABLE_WRITE_MESSAGES
from service.domain import buildings, registry

READS = {"GET", "HEAD"}


def _down(*_args: Any, **_kwargs: Any) -> Any:
    raise OperationalError("SELECT 1", {}, Exception("server closed the connection"))


def test_every_write_route_has_its_own_message_and_no_message_is_stale(app) -> None:  # type: ignore[no-untyped-def]
    # The OpenAPI paths are the route templates the handler looks up (every write route is in the schema).
    writes = {
        (method.upper(), path)
        for path, operations in app.openapi()["paths"].items()
        for method in operations
        if method.upper() not in READS
    }
    assert writes == set(UNAVAILABLE_WRITE_MESSAGES)


@pytest.mark.parametrize(
    ("method", "path", "patch", "key"),
    [
        ("POST", "/v1/buildings", (buildings, "create"), ("POST", "/v1/buildings")),
        ("POST", "/v1/buildings/{id}/rollback", (registry, "rollback"), ("POST", "/v1/buildings/{building_id}/rollback")),
        ("GET", "/v1/buildings", (buildings, "get_all"), None),
    ],
)
def test_the_503_message_is_the_endpoints(  # type: ignore[no-untyped-def]
    client, admin_headers, make_building, monkeypatch, method, path, patch, key
) -> None:
    building = make_building()
    monkeypatch.setattr(*patch, _down)
    body = {"name": "b", "timezone": "UTC"} if path == "/v1/buildings" else {}
    response = client.request(
        method, path.replace("{id}", building.id), json=body if method == "POST" else None, headers=admin_headers
    )
    assert response.status_code == 503, response.text
    assert response.headers["Retry-After"] == "5"
    error = response.json()["error"]
    assert error["code"] == "database_unavailable"
    assert error["message"] == (UNAVAILABLE_READ_MESSAGE if key is None else UNAVAILABLE_WRITE_MESSAGES[key])
