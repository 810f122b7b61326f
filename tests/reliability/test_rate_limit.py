"""The per-token ingestion rate limit: a token bucket, 429 with Retry-After in the error shape, nothing written."""

from __future__ import annotations

from typing import Any

import pytest
from sqlalchemy import Engine, func, select

from service.api.app import create_app
from service.api.middleware import TokenBucketLimiter
from service.storage.models import Reading
from tests.conftest import T0, TestClient, readings_series


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_bucket_grants_the_burst_then_refills_at_the_rate() -> None:
    clock = FakeClock()
    limiter = TokenBucketLimiter(rate_per_s=2.0, burst=3, clock=clock)
    assert [limiter.acquire("a") for _ in range(3)] == [0.0, 0.0, 0.0]
    assert limiter.acquire("a") == pytest.approx(0.5)  # one token every 0.5 s
    assert limiter.acquire("b") == 0.0  # buckets are per key
    clock.now += 0.5
    assert limiter.acquire("a") == 0.0
    clock.now += 100.0  # never more than the burst
    assert [limiter.acquire("a") for _ in range(4)][-1] > 0.0


def test_bucket_count_is_bounded() -> None:
    limiter = TokenBucketLimiter(rate_per_s=1.0, burst=1, max_keys=10, clock=FakeClock())
    for i in range(1000):
        limiter.acquire(f"token-{i}")
    assert len(limiter._buckets) == 10


def count(engine: Engine, building_id: str) -> int:
    with engine.connect() as conn:
        return int(conn.execute(select(func.count()).select_from(Reading).where(Reading.building_id == building_id)).scalar_one())


def test_ingestion_past_the_limit_is_429_with_retry_after_and_writes_nothing(
    settings_factory: Any, engine: Engine, admin_headers: dict[str, str]
) -> None:
    app = create_app(settings_factory(rate_limit_per_s=0.01, rate_limit_burst=2), engine=engine)
    with TestClient(app) as client:
        made = [client.post("/v1/buildings", json={"name": n, "timezone": "UTC"}, headers=admin_headers).json() for n in "ab"]
        a, b = ({"Authorization": f"Bearer {m['gateway_token']}"} for m in made)
        url = f"/v1/buildings/{made[0]['id']}/readings"
        for i in range(2):
            ok = client.post(url, json={"readings": readings_series(1, start=T0.replace(hour=i))}, headers=a)
            assert ok.status_code == 200
        limited = client.post(url, json={"readings": readings_series(4, start=T0.replace(hour=5))}, headers=a)
        assert limited.status_code == 429
        assert 1 <= int(limited.headers["Retry-After"]) <= 100
        error = limited.json()["error"]
        assert error["code"] == "too_many_requests" and error["details"] == []
        assert "nothing was written" in error["message"] and "MODNN_RATE_LIMIT_PER_S" in error["message"]
        assert count(engine, made[0]["id"]) == 2
        # Forecasts share the token's bucket; reads and decisions are not limited.
        forecast = client.post(
            f"/v1/buildings/{made[0]['id']}/forecasts",
            json={"issued_at": T0.isoformat(), "points": []},
            headers=a,
        )
        assert forecast.status_code == 429
        # So do the readings that come with a decision's request (POST .../decision): nothing written.
        combined = client.post(f"/v1/buildings/{made[0]['id']}/decision", headers=a, json={
            "at": T0.replace(hour=7).isoformat(), "readings": readings_series(1, start=T0.replace(hour=7))})
        assert combined.status_code == 429 and combined.json()["error"]["code"] == "too_many_requests"
        assert count(engine, made[0]["id"]) == 2
        assert client.get(url, headers=a).status_code == 200
        decision = client.get(f"/v1/buildings/{made[0]['id']}/decision", params={"at": T0.isoformat()}, headers=a)
        assert decision.status_code == 200
        # Another token has its own bucket.
        other = client.post(f"/v1/buildings/{made[1]['id']}/readings", json={"readings": readings_series(1)}, headers=b)
        assert other.status_code == 200
        # No token: authentication answers, not the limiter.
        assert client.post(url, json={"readings": []}).status_code == 401


def test_limit_zero_turns_it_off(settings_factory: Any, engine: Engine, admin_headers: dict[str, str]) -> None:
    app = create_app(settings_factory(rate_limit_per_s=0, rate_limit_burst=1), engine=engine)
    with TestClient(app) as client:
        made = client.post("/v1/buildings", json={"name": "a", "timezone": "UTC"}, headers=admin_headers).json()
        headers = {"Authorization": f"Bearer {made['gateway_token']}"}
        for i in range(5):
            response = client.post(
                f"/v1/buildings/{made['id']}/readings",
                json={"readings": readings_series(1, start=T0.replace(hour=i))},
                headers=headers,
            )
            assert response.status_code == 200


def test_defaults_are_generous(monkeypatch: pytest.MonkeyPatch) -> None:
    from service.config import Settings

    for name in [n for n in __import__("os").environ if n.startswith("MODNN_")]:
        monkeypatch.delenv(name)

    s = Settings(_env_file=None)  # type: ignore[call-arg]
    # The simulated closed loop posts about 1.25 ingestion requests per step at up to ~100 steps/s.
    assert s.rate_limit_per_s >= 500 and s.rate_limit_burst >= 1000
