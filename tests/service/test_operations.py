"""Health, readiness, metrics, OpenAPI, and the one error shape for framework errors."""

from __future__ import annotations

import re

from tests.conftest import TestClient, readings_series


def test_healthz(client) -> None:  # type: ignore[no-untyped-def]
    assert client.get("/healthz").json() == {"status": "ok"}


def test_readyz_when_migrated(client) -> None:  # type: ignore[no-untyped-def]
    from service.storage import migrate

    assert client.get("/readyz").json() == {"status": "ready", "revision": migrate.head_revision()}


def test_readyz_when_not_migrated(settings_factory, fresh_db_url) -> None:  # type: ignore[no-untyped-def]
    from service.api.app import create_app
    from service.storage import migrate

    app = create_app(settings_factory(database_url=fresh_db_url))
    with TestClient(app) as client:
        response = client.get("/readyz")
    assert response.status_code == 503
    assert response.json() == {
        "error": {
            "code": "not_migrated",
            "message": f"database at revision None, code expects {migrate.head_revision()}: run 'modnn migrate'",
            "details": [],
        }
    }


def test_readyz_and_requests_when_database_is_down(settings_factory, admin_headers) -> None:  # type: ignore[no-untyped-def]
    from service.api.app import create_app

    # A port nothing listens on: connection refused at once.
    app = create_app(
        settings_factory(database_url="postgresql+psycopg://postgres@127.0.0.1:1/none?connect_timeout=2")
    )
    with TestClient(app) as client:
        ready = client.get("/readyz")
        assert ready.status_code == 503 and ready.json()["error"]["code"] == "database_unavailable"
        assert client.get("/healthz").status_code == 200  # alive all the same
        response = client.post(
            "/v1/buildings/x/readings",
            json={"readings": readings_series(2)},
            headers={"Authorization": "Bearer mgw_x"},
        )
        assert response.status_code == 503
        assert response.json()["error"]["code"] == "database_unavailable"


def test_framework_errors_have_the_error_shape(client) -> None:  # type: ignore[no-untyped-def]
    assert client.get("/v1/nothing-here").json() == {
        "error": {"code": "not_found", "message": "Not Found", "details": []}
    }
    response = client.delete("/v1/buildings")
    assert response.status_code == 405
    assert response.json() == {
        "error": {"code": "method_not_allowed", "message": "Method Not Allowed", "details": []}
    }
    assert response.headers["allow"]  # Starlette names the methods of the matching route


def test_metrics_exposition(client, make_building) -> None:  # type: ignore[no-untyped-def]
    b = make_building()
    client.post(b.url("/readings"), json={"readings": readings_series(3)}, headers=b.headers)
    client.get("/v1/unknown/path")
    response = client.get("/metrics")
    assert response.status_code == 200
    assert response.headers["content-type"].startswith("text/plain; version=0.0.4")
    text = response.text
    assert (
        'modnn_http_requests_total{method="POST",route="/v1/buildings/{building_id}/readings",status="200"} 1'
        in text
    )
    assert 'modnn_http_requests_total{method="GET",route="unmatched",status="404"} 1' in text
    assert 'modnn_readings_ingested_total{result="inserted"} 3' in text
    assert 'modnn_decisions_total{source="fallback"} 0' in text
    assert 'modnn_decisions_total{source="policy"} 0' in text
    assert re.search(
        r'modnn_http_request_duration_seconds_bucket\{method="POST",route="/v1/buildings/\{building_id\}/readings",le="\+Inf"\} 1',
        text,
    )
    assert "# TYPE modnn_http_request_duration_seconds histogram" in text
    # Every sample line parses as `name{labels} value`.
    for line in text.splitlines():
        if not line.startswith("#"):
            assert re.fullmatch(r'[a-z_]+(\{([a-z_]+="[^"]*",?)*\})? (-?[0-9.e+]+|\+Inf)', line), line


def test_metrics_registry_is_reusable(app) -> None:  # type: ignore[no-untyped-def]
    metrics = app.state.metrics
    metrics.decisions.inc(source="fallback")
    runs = metrics.registry.counter("modnn_training_runs_total", "Training runs by outcome.", ("outcome",))
    runs.inc(outcome="promoted")
    assert metrics.registry.counter("modnn_training_runs_total", "again", ("outcome",)) is runs
    text = metrics.render()
    assert 'modnn_decisions_total{source="fallback"} 1' in text
    assert 'modnn_training_runs_total{outcome="promoted"} 1' in text


def test_openapi_has_tags_examples_and_error_model(client) -> None:  # type: ignore[no-untyped-def]
    spec = client.get("/openapi.json").json()
    assert {t["name"] for t in spec["tags"]} >= {"buildings", "readings", "forecasts", "operations"}
    post = spec["paths"]["/v1/buildings/{building_id}/readings"]["post"]
    assert post["tags"] == ["readings"]
    assert {"401", "403", "413", "422", "503"} <= set(post["responses"])
    assert post["responses"]["422"]["content"]["application/json"]["schema"]["$ref"].endswith(
        "/ErrorResponse"
    )
    schemas = spec["components"]["schemas"]
    assert schemas["ReadingCreate"]["additionalProperties"] is False
    assert schemas["ReadingCreate"]["examples"][0]["zone_temp_c"] == 24.3
    assert "examples" in schemas["BuildingCreate"]
    assert "HTTPBearer" in spec["components"]["securitySchemes"]


def test_unexpected_error_is_a_logged_500_with_the_error_shape(app, caplog) -> None:  # type: ignore[no-untyped-def]
    def boom() -> None:
        raise RuntimeError("kaboom")

    app.add_api_route("/boom", boom)
    with TestClient(app, raise_server_exceptions=False) as client:
        response = client.get("/boom")
    assert response.status_code == 500
    assert response.json() == {
        "error": {"code": "internal_error", "message": "internal error; the failure was logged", "details": []}
    }
    assert "kaboom" not in response.text  # no internals leak to the caller
    assert any("unhandled error during GET /boom" in r.getMessage() for r in caplog.records)
