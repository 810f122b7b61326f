"""The credentials file of one building: its id, its gateway token and the service's URL.

Written once by ``modnn-bridge provision`` (simulator_bridge.provision), read by
``modnn-gateway`` (``service.credentials`` in its TOML file) and ``modnn-bridge run --credentials``.
Standard library only.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

CREDENTIALS_VERSION = 1


class CredentialsError(Exception):
    """A credentials file is missing or unusable; the message says what to do."""


@dataclass(frozen=True)
class Credentials:
    """What a gateway needs to talk to the service for one building (the file's content)."""

    building_id: str
    gateway_token: str
    name: str = ""
    timezone: str = ""
    service_url: str = ""  # the URL provisioning used (a default for `run --credentials`)
    created_at: str = ""  # ISO 8601, UTC, when the building was created
    version: int = CREDENTIALS_VERSION


def load_credentials(path: str | Path) -> Credentials:
    """Read a credentials file; raise CredentialsError if it is missing or unusable."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CredentialsError(
            f"credentials file {path} does not exist; run 'modnn-bridge provision' first"
        ) from None
    except (OSError, ValueError) as exc:
        raise CredentialsError(
            f"credentials file {path} is unreadable ({exc}); delete it to provision again"
        ) from exc
    if not isinstance(data, dict):
        raise CredentialsError(f"credentials file {path} is not a JSON object; delete it to provision again")
    missing = [k for k in ("building_id", "gateway_token") if not isinstance(data.get(k), str) or not data[k]]
    if missing:
        raise CredentialsError(
            f"credentials file {path} lacks {', '.join(missing)}; delete it to provision again"
        )
    known = Credentials.__dataclass_fields__
    return Credentials(**{k: v for k, v in data.items() if k in known})


def save_credentials(path: str | Path, credentials: Credentials) -> None:
    """Write the credentials atomically, readable by the owner only (0600)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".credentials-", dir=path.parent)
    try:
        os.fchmod(fd, 0o600)
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            json.dump(asdict(credentials), f, indent=2)
            f.write("\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
