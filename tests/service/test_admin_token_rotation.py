"""Admin token rotation without downtime: MODNN_ADMIN_TOKEN_PREVIOUS is accepted beside the new token.

Every admin route and the decision route take either token while it is set; unset, only the new
one. The previous token is held to the admin token's strength rule and must differ from it; the
training child receives both (its settings go through a pipe, secrets included).
"""

from __future__ import annotations

import json
from datetime import timedelta

import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError

from service.api.app import create_app
from service.config import Settings
from service.domain.worker import settings_to_json
from tests.conftest import ADMIN_TOKEN, T0, readings_series

OLD = "old-admin-token-0123456789abcdef"



def test_the_previous_token_is_checked_like_the_admin_token() -> None:
    with pytest.raises(ValidationError, match="MODNN_ADMIN_TOKEN_PREVIOUS is the admin token itself"):
        Settings(_env_file=None, env="production", admin_token="x" * 40, admin_token_previous="x" * 40)  # type: ignore[call-arg]
    for weak in ("changethis", "short"):
        with pytest.raises(ValidationError, match="MODNN_ADMIN_TOKEN_PREVIOUS is a placeholder or shorter"):
            Settings(_env_file=None, env="production", admin_token="x" * 40, admin_token_previous=weak)  # type: ignore[call-arg]
    s = Settings(_env_file=None, env="production", admin_token="x" * 40, admin_token_previous="")  # type: ignore[call-arg]
    assert s.admin_token_previous is None and s.admin_tokens == ("x" * 40,)  # empty: not set
    s = Settings(_env_file=None, env="production", admin_token="x" * 40, admin_token_previous=OLD)  # type: ignore[call-arg]
    assert s.admin_tokens == ("x" * 40, OLD) and OLD not in repr(s)
    child = Settings(_env_file=None, **json.loads(settings_to_json(s)))  # type: ignore[call-arg]
    assert child.admin_tokens == ("x" * 40, OLD)


@pytest.mark.parametrize("previous", [OLD, None])
def test_during_a_rotation_both_tokens_are_admin(settings_factory, engine, previous) -> None:  # type: ignore[no-untyped-def]
    app = create_app(settings_factory(admin_token_previous=previous), engine=engine)
    new, old = ({"Authorization": f"Bearer {t}"} for t in (ADMIN_TOKEN, OLD))
    with TestClient(app) as client:
        created = client.post("/v1/buildings", json={"name": "rotated", "timezone": "Etc/GMT+7"}, headers=new)
        assert created.status_code == 201, created.text
        b = created.json()
        gateway = {"Authorization": f"Bearer {b['gateway_token']}"}
        rows = readings_series(8, start=T0 + timedelta(minutes=15))
        assert client.post(f"/v1/buildings/{b['id']}/readings", json={"readings": rows}, headers=gateway).status_code == 200
        at = (T0 + timedelta(hours=2)).isoformat()
        paths = ["/v1/buildings", f"/v1/buildings/{b['id']}", f"/v1/buildings/{b['id']}/models",
                 "/v1/dashboard/buildings"]
        for path in paths:
            assert client.get(path, headers=new).status_code == 200, path
            assert client.get(path, headers=old).status_code == (200 if previous else 401), path
        for headers, allowed in ((new, True), (old, previous is not None), (gateway, True)):
            r = client.get(f"/v1/buildings/{b['id']}/decision", params={"at": at}, headers=headers)
            assert r.status_code == (200 if allowed else 401), r.text
            if allowed:
                assert r.json()["source"] == "fallback"  # no champion: the fallback, for either admin token
        # The previous token is an admin token, not a gateway's: it does not shadow the gateway cache.
        assert client.get(f"/v1/buildings/{b['id']}/decision", params={"at": at}, headers=gateway).status_code == 200
