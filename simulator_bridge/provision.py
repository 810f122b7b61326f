"""Create the testbed house in the service once and keep its credentials in a file.

``modnn-bridge provision`` is the one-shot step before ``modnn-bridge run --credentials FILE``
in the virtual testbed (deploy/docker-compose.yml): it waits for the service to be ready,
creates the building with ``POST /v1/buildings`` (admin token, read from an environment
variable so it never shows in a process list) and writes ``{building_id, gateway_token, ...}``
to FILE, mode 0600, atomically (a temporary file renamed into place).

Idempotent: when FILE already exists it is reused and nothing is created; the gateway token
in it is checked against the service (``GET /v1/buildings/{id}`` as the gateway), so a file
that outlived its database (the volume kept, the database reset) fails loudly instead of
feeding a run that would only get 401s.

What it cannot do: the service shows a gateway token once, at creation, so if FILE is lost a
second run creates a second building (it warns when a building of the same name exists; the
first one stays, there is no delete endpoint). Only HTTP: the bridge never imports the service.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any
from urllib.parse import quote

import httpx

from gateway.credentials import (  # noqa: F401  (re-exported: the file's format lives with the gateway)
    CREDENTIALS_VERSION,
    Credentials,
    CredentialsError,
    load_credentials,
    save_credentials,
)

logger = logging.getLogger(__name__)


class ProvisionError(CredentialsError):
    """Provisioning failed; the message says what to do (a CredentialsError: an existing file may be unusable)."""


@dataclass(frozen=True)
class ProvisionResult:
    """The credentials in the file and whether this call created the building."""

    credentials: Credentials
    created: bool


def _error_text(response: httpx.Response) -> str:
    try:
        body = response.json()
        message = body["error"]["message"]
    except (ValueError, KeyError, TypeError):
        message = response.text[:300]
    return f"HTTP {response.status_code}: {message}"


def wait_until_ready(
    client: httpx.Client, *, wait_s: float, poll_s: float = 1.0, progress: Callable[[str], None] | None = None
) -> None:
    """Poll ``GET /readyz`` until it answers 200 (database up and migrated), or raise after wait_s."""
    deadline = time.monotonic() + wait_s
    last = "no answer yet"
    announced = False
    while True:
        try:
            response = client.get("/readyz")
            if response.status_code == 200:
                return
            last = _error_text(response)
        except httpx.HTTPError as exc:
            last = f"{type(exc).__name__}: {exc}"
        if time.monotonic() >= deadline:
            raise ProvisionError(f"service at {client.base_url} not ready after {wait_s:.0f} s ({last})")
        if progress is not None and not announced:
            progress(f"waiting for the service at {client.base_url} to be ready ({last})")
            announced = True
        time.sleep(poll_s)


def provision(
    *,
    service_url: str,
    admin_token: str,
    name: str,
    timezone: str,
    credentials_path: str | Path,
    building: dict[str, Any] | None = None,
    wait_s: float = 120.0,
    timeout_s: float = 10.0,
    poll_s: float = 1.0,
    transport: httpx.BaseTransport | None = None,
    progress: Callable[[str], None] | None = None,
) -> ProvisionResult:
    """Create the building once and store its credentials; reuse (and check) an existing file.

    ``building`` holds further fields of the ``POST /v1/buildings`` body (comfort, hvac, peak);
    the service's defaults are the testbed's.
    """
    path = Path(credentials_path)
    existing = load_credentials(path) if path.exists() else None
    with httpx.Client(base_url=service_url.rstrip("/"), timeout=timeout_s, transport=transport) as client:
        wait_until_ready(client, wait_s=wait_s, poll_s=poll_s, progress=progress)
        if existing is not None:
            response = client.get(
                f"/v1/buildings/{quote(existing.building_id, safe='')}",
                headers={"Authorization": f"Bearer {existing.gateway_token}"},
            )
            if response.status_code != 200:
                raise ProvisionError(
                    f"the service does not accept the credentials in {path} for building "
                    f"{existing.building_id} ({_error_text(response)}); was its database reset? "
                    "Delete the file to create a new building."
                )
            return ProvisionResult(existing, created=False)
        admin = {"Authorization": f"Bearer {admin_token}"}
        _warn_same_name(client, admin, name, progress)
        response = client.post(
            "/v1/buildings", json={**(building or {}), "name": name, "timezone": timezone}, headers=admin
        )
        if response.status_code != 201:
            raise ProvisionError(f"POST /v1/buildings failed: {_error_text(response)}")
        body = response.json()
        credentials = Credentials(
            building_id=str(body["id"]),
            gateway_token=str(body["gateway_token"]),
            name=str(body.get("name", name)),
            timezone=str(body.get("timezone", timezone)),
            service_url=service_url,
            created_at=datetime.now(UTC).isoformat(timespec="seconds"),
        )
    try:
        save_credentials(path, credentials)
    except OSError as exc:
        # The token is shown once: without the file the building cannot be used. Say which one it is.
        raise ProvisionError(
            f"building {credentials.building_id} was created but {path} could not be written ({exc})"
        ) from exc
    return ProvisionResult(credentials, created=True)


def _warn_same_name(
    client: httpx.Client, admin: dict[str, str], name: str, progress: Callable[[str], None] | None
) -> None:
    """Warn when a building of this name exists already (its credentials file was probably lost)."""
    try:
        response = client.get("/v1/buildings", params={"limit": 1000}, headers=admin)
        if response.status_code != 200:
            return  # the POST below reports auth problems with the service's own message
        same = [b["id"] for b in response.json().get("buildings", []) if b.get("name") == name]
    except (httpx.HTTPError, ValueError, KeyError, TypeError, AttributeError):
        return
    if same:
        message = (
            f"a building named {name!r} exists already ({', '.join(same)}) but there is no credentials "
            "file; creating another one (a gateway token is shown only at creation)"
        )
        logger.warning("%s", message)
        if progress is not None:
            progress(message)


def etc_zone(utc_offset_h: float) -> str:
    """Return the IANA fixed-offset zone of a standard-time UTC offset (POSIX sign: UTC-7 is Etc/GMT+7)."""
    if utc_offset_h != int(utc_offset_h):
        raise ValueError(f"UTC offset {utc_offset_h} h is not a whole hour: pass --timezone")
    hours = -int(utc_offset_h)
    return "Etc/GMT" if hours == 0 else f"Etc/GMT{hours:+d}"
