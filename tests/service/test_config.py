"""Settings: defaults, parsing, and the refusal of unsafe admin tokens outside development."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from service.config import Settings


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    import os

    for name in list(os.environ):
        if name.startswith("MODNN_"):
            monkeypatch.delenv(name)


def test_defaults() -> None:
    s = Settings(_env_file=None)  # type: ignore[call-arg]
    assert s.env == "development"
    assert s.database_url == "sqlite:///./modnn.db"
    assert s.retrain_cron == "0 2 * * *"
    assert (s.retrain_every_days, s.first_training_days) == (7, 14)
    assert s.scheduler_in_process is True  # SQLite: one process owns the file
    assert (s.decision_max_reading_age_min, s.decision_budget_ms) == (30, 500)
    assert s.champion_cache_size == 64
    assert s.max_batch_rows == 10_000
    assert s.max_past_days == 0  # off: the testbed and demo post simulated 2017 timestamps
    assert s.forecast_keep_days == 14
    assert s.cors_origins == []


def test_environment_is_read_with_prefix(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MODNN_DATABASE_URL", "postgresql://u@db:5432/modnn")
    monkeypatch.setenv("MODNN_CORS_ORIGINS", "http://a.example, http://b.example")
    monkeypatch.setenv("MODNN_GATE_MMD_MAX", "0.07")
    monkeypatch.setenv("MODNN_MAX_BATCH_ROWS", "500")
    monkeypatch.setenv("MODNN_MAX_PAST_DAYS", "400")
    s = Settings(_env_file=None)  # type: ignore[call-arg]
    assert s.max_past_days == 400
    assert s.database_url == "postgresql+psycopg://u@db:5432/modnn"  # psycopg 3, not psycopg2
    assert s.cors_origins == ["http://a.example", "http://b.example"]
    assert s.gate_mmd_max == 0.07
    assert s.max_batch_rows == 500
    assert s.scheduler_in_process is False  # Postgres: run `modnn scheduler` separately


@pytest.mark.parametrize("token", [None, "", "changethis", "CHANGEME", "short-token"])
def test_production_refuses_missing_or_placeholder_admin_token(token: str | None) -> None:
    kwargs = {} if token is None else {"admin_token": token}
    with pytest.raises(ValidationError, match="MODNN_ADMIN_TOKEN"):
        Settings(_env_file=None, env="production", **kwargs)  # type: ignore[call-arg]


def test_production_accepts_a_real_token_and_development_a_placeholder() -> None:
    s = Settings(_env_file=None, env="production", admin_token="x" * 40)  # type: ignore[call-arg]
    assert s.admin_token.get_secret_value() == "x" * 40
    assert "x" * 40 not in repr(s)  # a secret is not printed
    assert Settings(_env_file=None, env="development").admin_token.get_secret_value() == "changethis"  # type: ignore[call-arg]


def test_unknown_env_is_refused() -> None:
    with pytest.raises(ValidationError):
        Settings(_env_file=None, env="staging")  # type: ignore[call-arg]


def test_champion_cache_size_is_read_and_must_be_positive(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MODNN_CHAMPION_CACHE_SIZE", "3")
    assert Settings(_env_file=None).champion_cache_size == 3  # type: ignore[call-arg]
    monkeypatch.setenv("MODNN_CHAMPION_CACHE_SIZE", "0")
    with pytest.raises(ValidationError, match="champion_cache_size"):
        Settings(_env_file=None)  # type: ignore[call-arg]
