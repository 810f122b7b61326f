"""Property-based fuzzing of the whole OpenAPI schema (schemathesis over the ASGI app), with and without tokens.

Every operation of ``/openapi.json`` gets generated requests (schema-valid and schema-violating
bodies, queries and paths, derandomized so a CI run is repeatable). Each one is sent as four callers (no token, a wrong token, a
building's gateway token, the admin token), once with the generated building id and once
with a real building's id so the requests get past the 404/403 into the handlers. Every
response must not be a 5xx, must have a status the schema documents, the declared content
type, and a body that matches the documented schema.

Bounded for CI: ``MODNN_FUZZ_EXAMPLES`` examples per operation (default 6; up to 8 calls each).
Runs on SQLite only: the handlers are the same, and the backends have their own tests.
"""

from __future__ import annotations

import os
from typing import Any

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from schemathesis.checks import (
    content_type_conformance,
    not_a_server_error,
    response_schema_conformance,
    status_code_conformance,
)
from schemathesis.generation import GenerationMode

from service.api.app import create_app
from tests.conftest import ADMIN_TOKEN, readings_series

EXAMPLES = int(os.environ.get("MODNN_FUZZ_EXAMPLES", "6"))
CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_schema_conformance]


@pytest.fixture
def fuzz_target(settings_factory: Any, engine: Any) -> dict[str, Any]:
    """The app (its own engine, no rate limit) with one building that has a day of readings."""
    from tests.conftest import TestClient

    app = create_app(settings_factory(rate_limit_per_s=0), engine=engine)
    with TestClient(app) as client:
        made = client.post(
            "/v1/buildings", json={"name": "fuzz", "timezone": "UTC"}, headers={"Authorization": f"Bearer {ADMIN_TOKEN}"}
        ).json()
        gateway = {"Authorization": f"Bearer {made['gateway_token']}"}
        assert client.post(f"/v1/buildings/{made['id']}/readings", json={"readings": readings_series(96)}, headers=gateway).status_code == 200
    return {"app": app, "building_id": made["id"], "gateway": gateway}


def _operations() -> list[tuple[str, str]]:
    """(METHOD, path) of every operation, read from the schema of an app that is never served."""
    from service.config import Settings

    app = create_app(Settings(_env_file=None, database_url="sqlite://", scheduler_in_process=False))  # type: ignore[call-arg]
    loaded = schemathesis.openapi.from_asgi("/openapi.json", app)
    return [(op.method.upper(), op.path) for op in (r.ok() for r in loaded.get_all_operations())]


OPERATIONS = _operations()
CALLERS = {
    "no token": None,
    "wrong token": {"Authorization": "Bearer mgw_not-a-real-token"},
    "admin": {"Authorization": f"Bearer {ADMIN_TOKEN}"},
}


def check_case(case: Any, target: dict[str, Any]) -> None:
    """Send the case as every caller, with the generated and with the real building id; validate each answer."""
    callers = {**CALLERS, "gateway": target["gateway"]}
    building_ids: list[str | None] = [None]
    if case.path_parameters and "building_id" in case.path_parameters:
        building_ids.append(target["building_id"])
    generated = dict(case.path_parameters or {})
    for building_id in building_ids:
        case.path_parameters = {**generated, "building_id": building_id} if building_id else generated
        for headers in callers.values():
            case.headers = {k: v for k, v in (case.headers or {}).items() if k.lower() != "authorization"}
            if headers:
                case.headers.update(headers)
            case.call_and_validate(checks=CHECKS)


@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)
@pytest.mark.parametrize(("method", "path"), OPERATIONS, ids=[f"{m} {p}" for m, p in OPERATIONS])
def test_no_5xx_and_every_response_matches_its_schema(method: str, path: str, fuzz_target: dict[str, Any]) -> None:
    live = schemathesis.openapi.from_asgi("/openapi.json", fuzz_target["app"])
    operation = live[path][method]

    # Schema-valid requests and schema-violating ones (wrong types, missing fields, bad formats).
    cases = st.one_of(operation.as_strategy(GenerationMode.POSITIVE), operation.as_strategy(GenerationMode.NEGATIVE))

    @given(case=cases)
    @settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True,
              database=None)
    def fuzz(case: Any) -> None:
        check_case(case, fuzz_target)

    fuzz()
