"""The OpenAPI document: FastAPI's, plus what depends on the settings and the links between operations.

FastAPI builds the document from the routes and the pydantic schemas (which state the formats,
patterns, ranges and enums validation enforces, see service.api.schemas). :func:`install_openapi`
adds, once per app, what the schemas cannot know:

- ``maxItems`` of the batch bodies: ``MODNN_MAX_BATCH_ROWS`` (413 past it);
- a reading's timestamp years: up to the year of the server clock plus ``MODNN_MAX_FUTURE_HOURS``
  (and from the clock minus ``MODNN_MAX_PAST_DAYS`` when set), as of when the document is built; the
  bounds themselves are the instants, checked against the clock of each request;
- OpenAPI links from the operations that create or list resources to the operations that take their
  identifiers (a building's id, a training run's id, a model version), so that a client generator or a
  stateful fuzzer (schemathesis) can follow them: ``POST /v1/buildings`` -> every building operation,
  ``POST .../training-runs`` -> the run, ``GET .../models`` -> each version's operations and the run
  that trained it.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from datetime import UTC, datetime, timedelta
from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi

from service.api.schemas.common import FIRST_YEAR, LAST_YEAR, timestamp_pattern
from service.config import Settings

# (method, path, status) of a response -> the link parameters it supplies: target path parameter ->
# runtime expression. A link goes to every operation whose path parameters are all supplied, plus the
# building's when the source has one in its own path ($request.path.building_id).
LINK_SOURCES: dict[tuple[str, str, str], dict[str, str]] = {
    ("post", "/v1/buildings", "201"): {"building_id": "$response.body#/id"},
    ("get", "/v1/buildings", "200"): {"building_id": "$response.body#/buildings/0/id"},
    ("get", "/v1/dashboard/buildings", "200"): {"building_id": "$response.body#/buildings/0/id"},
    ("post", "/v1/buildings/{building_id}/training-runs", "202"): {
        "building_id": "$response.body#/building_id",
        "run_id": "$response.body#/id",
    },
    ("get", "/v1/buildings/{building_id}/training-runs", "200"): {
        "building_id": "$request.path.building_id",
        "run_id": "$response.body#/training_runs/0/id",
    },
    ("get", "/v1/buildings/{building_id}/training-runs/{run_id}", "200"): {
        "building_id": "$response.body#/building_id",
        "version": "$response.body#/versions/0/version",
    },
    ("get", "/v1/training-runs/{run_id}", "200"): {
        "building_id": "$response.body#/building_id",
        "version": "$response.body#/versions/0/version",
    },
    ("get", "/v1/buildings/{building_id}/models", "200"): {
        "building_id": "$request.path.building_id",
        "version": "$response.body#/models/0/version",
        "run_id": "$response.body#/models/0/training_run_id",
    },
    ("get", "/v1/buildings/{building_id}/models/{version}", "200"): {
        "building_id": "$request.path.building_id",
        "version": "$response.body#/version",
        "run_id": "$response.body#/training_run_id",
    },
}

_PATH_PARAMETER = re.compile(r"\{([^}]+)\}")


def install_openapi(app: FastAPI, settings: Settings) -> None:
    """Make ``app.openapi()`` return FastAPI's document completed by :func:`complete` (built once)."""

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            document = get_openapi(
                title=app.title,
                version=app.version,
                openapi_version=app.openapi_version,
                description=app.description,
                routes=app.routes,
                tags=app.openapi_tags,
            )
            app.openapi_schema = complete(document, settings, now=datetime.now(UTC))
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]


def complete(document: dict[str, Any], settings: Settings, *, now: datetime) -> dict[str, Any]:
    """Add the settings' limits and the links to FastAPI's document (in place; returned)."""
    schemas = document.get("components", {}).get("schemas", {})
    for name, field in (("ReadingBatchCreate", "readings"), ("DecisionRequest", "readings"), ("ForecastCreate", "points")):
        if name in schemas:
            schemas[name]["properties"][field]["maxItems"] = settings.max_batch_rows
    reading = schemas.get("ReadingCreate")
    if reading is not None:
        _reading_years(reading["properties"]["timestamp"], settings, now)
    _add_links(document.get("paths", {}))
    return document


def _reading_years(timestamp: dict[str, Any], settings: Settings, now: datetime) -> None:
    latest = now + timedelta(hours=settings.max_future_hours)
    earliest = now - timedelta(days=settings.max_past_days) if settings.max_past_days else None
    first = max(FIRST_YEAR, earliest.year) if earliest is not None else FIRST_YEAR
    last = min(LAST_YEAR, latest.year)
    timestamp["pattern"] = timestamp_pattern(grid=True, first_year=min(first, last), last_year=last)
    bounds = f"at most MODNN_MAX_FUTURE_HOURS ({settings.max_future_hours:g} h) after the server clock"
    if settings.max_past_days:
        bounds += f" and at most MODNN_MAX_PAST_DAYS ({settings.max_past_days:g} days) before it"
    timestamp["description"] = (
        f"{timestamp.get('description', '')}; {bounds} (the pattern's years are those bounds' years "
        "when this document was built)"
    )


def _operations(paths: dict[str, Any]) -> Iterable[tuple[str, str, dict[str, Any]]]:
    for path, item in paths.items():
        for method, operation in item.items():
            if isinstance(operation, dict) and "operationId" in operation:
                yield method, path, operation


def _link_name(operation: dict[str, Any]) -> str:
    """The target's short name: its operationId without FastAPI's path-and-method suffix."""
    return str(operation["operationId"]).split("_v1_", 1)[0]


def _add_links(paths: dict[str, Any]) -> None:
    operations = list(_operations(paths))
    for (method, path, status), supplies in LINK_SOURCES.items():
        source = paths.get(path, {}).get(method)
        if source is None or status not in source.get("responses", {}):
            continue
        # A source that supplies more than the building links to the operations taking that more.
        primary = set(supplies) - {"building_id"} or set(supplies)
        links: dict[str, Any] = {}
        for target_method, target_path, target in operations:
            needs = set(_PATH_PARAMETER.findall(target_path))
            if not needs <= set(supplies) or not needs & primary:
                continue
            if (target_method, target_path) == (method, path):
                continue  # no link to itself
            links[_link_name(target)] = {
                "operationId": target["operationId"],
                "parameters": {f"path.{name}": supplies[name] for name in sorted(needs)},
            }
        if links:
            source["responses"][status]["links"] = links
