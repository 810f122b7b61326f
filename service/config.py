"""The service's one settings object.

Read once (``Settings()`` reads the ``MODNN_*`` environment and an optional
``.env`` file) at process start and passed down: the app factory, the CLI
commands and the domain take it as an argument instead of importing this
module's state.  Outside ``development`` it refuses a missing or placeholder
admin token, so a production process cannot start with a guessable one.
"""

from __future__ import annotations

import logging
from typing import Annotated, Any, Literal

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

logger = logging.getLogger(__name__)

# Admin tokens nobody should run with outside local development (compared lower-cased).
PLACEHOLDER_TOKENS = frozenset(
    {"", "changethis", "changeme", "change-me", "admin", "secret", "password", "token"}
)
# The shortest admin token accepted outside development (a 32-byte urlsafe token has 43 characters).
MIN_ADMIN_TOKEN_CHARS = 16
# Model kinds a training run may train; keep in step with service.ml.models.MODEL_KINDS (a test
# checks it; importing the ML package here would pull torch into every command).
MODEL_KINDS = ("modnn", "lstm")


def _is_weak_token(token: str) -> bool:
    """A placeholder (``changethis``, ...) or shorter than MIN_ADMIN_TOKEN_CHARS: refused outside development."""
    return token.strip().lower() in PLACEHOLDER_TOKENS or len(token) < MIN_ADMIN_TOKEN_CHARS


class Settings(BaseSettings):
    """Settings of one service process; every field is ``MODNN_<FIELD>`` in the environment."""

    # hide_input_in_errors: a refused setting must not print the input (the admin token, a database
    # URL with its password) into the error that `modnn serve` writes to its log.
    model_config = SettingsConfigDict(env_prefix="MODNN_", env_file=".env", extra="ignore", hide_input_in_errors=True)

    # --- process ---------------------------------------------------------------------------
    env: Literal["development", "production"] = "development"
    database_url: str = "sqlite:///./modnn.db"  # SQLAlchemy URL; postgresql:// is read as psycopg 3
    # Bearer token for building creation, training and promotion. The development default is a
    # placeholder that is refused outside development.
    admin_token: SecretStr = SecretStr("changethis")
    # Rotation without downtime: the old admin token, still accepted beside the new one while the
    # replicas restart and the clients (dashboard users, the provisioning scripts) switch; unset it
    # afterwards. Held to the same strength rule as the admin token.
    admin_token_previous: SecretStr | None = None
    cors_origins: Annotated[list[str], NoDecode] = Field(default_factory=list)  # comma-separated
    max_body_bytes: int = Field(default=8 * 1024 * 1024, gt=0)  # request body limit -> 413
    max_batch_rows: int = Field(default=10_000, gt=0)  # rows per readings/forecast batch -> 413
    max_future_hours: float = Field(default=24.0, ge=0)  # how far ahead of the server clock a reading may lie
    # How far behind the server clock a reading may lie, in days (older -> 422 naming the row and
    # field); 0 = no bound, the default. Late data is welcome, but a bogus 1970 reading would stretch
    # the data trigger's span and queue a training run. Off by default because the EnergyPlus
    # testbed and the demo post simulated 2017 timestamps (and the tests' series 2024 ones): any
    # bound a real deployment would pick (e.g. 400) rejects them. Set it in production.
    max_past_days: float = Field(default=0.0, ge=0)
    # Forecast retention, days: storing an issue deletes the building's points more than this before its
    # latest reading (the measured data is the anchor, not the server clock: simulated time works); 0 keeps
    # every issue forever (~170 MiB per building-year of hourly day-ahead issues on Postgres).
    forecast_keep_days: float = Field(default=14.0, ge=0)
    # Ingestion rate limit per bearer token (POST readings/forecasts): a token bucket refilled at
    # rate_limit_per_s requests a second holding at most rate_limit_burst; past it 429 + Retry-After.
    # Generous defaults, so the simulated closed loop (faster than real time) and the benchmarks are
    # never limited; a real gateway posts once per 15 minutes. rate_limit_per_s = 0 turns it off.
    rate_limit_per_s: float = Field(default=500.0, ge=0)
    rate_limit_burst: int = Field(default=1000, gt=0)

    # --- gate (training and promotion) --------------------------------------------------
    # MMD (Gaussian kernel) upper bound: 0.12, service.ml.gate's calibration (docs/models.md, "The models
    # and their metrics").
    gate_mmd_max: float = Field(default=0.12, gt=0)
    gate_mae_max_c: float = Field(default=1.0, gt=0)  # test MAE upper bound, degC
    gate_champion_margin_c: float = Field(default=0.1, ge=0)  # may be worse than the champion by this, degC

    # Model-version retention: after each training run, the artifacts (weights and control law) of
    # versions that are not the champion, not among the newest model_keep_artifacts versions and not
    # among the model_keep_artifacts previous champions a rollback can go back to are emptied; their
    # rows (metrics, gate report, history, audit) stay. 0 keeps every artifact (~0.6 MB a version).
    model_keep_artifacts: int = Field(default=10, ge=0)

    # --- schedule --------------------------------------------------------------------------
    retrain_cron: str = "0 2 * * *"  # nightly; crontab syntax, in the building's time zone
    retrain_every_days: int = Field(default=7, gt=0)  # retrain a building at most this often
    first_training_days: int = Field(default=14, gt=0)  # days of readings before the first training
    # Run the scheduler inside the API process. None -> True for SQLite (one process owns the file),
    # False for Postgres (run ``modnn scheduler`` as its own process).
    scheduler_in_process: bool | None = None

    # --- training runs (the registry issue) --------------------------------------------------
    # Kinds a run trains when the request names none (comma-separated); the LSTM is the challenger
    # the gate is expected to reject.
    training_kinds: Annotated[list[str], NoDecode] = Field(default_factory=lambda: list(MODEL_KINDS))
    training_timeout_s: float = Field(default=1800.0, gt=0)  # a run's child process is killed after this
    # Keep the next run's child process started (its imports done, seconds of CPU) while the worker
    # waits: a run then starts at once, for an idle process's memory. For many runs in a row (the demo).
    training_prestart: bool = False
    training_max_epochs: int | None = Field(default=None, gt=0)  # TrainConfig.max_epochs; None = its default
    training_max_seconds: float | None = Field(default=None, gt=0)  # TrainConfig.max_train_seconds per kind
    # Further TrainConfig fields as JSON, e.g. {"train_stride": 4, "model": {"hidden_size": 8}}.
    training_config: dict[str, Any] = Field(default_factory=dict)
    policy_max_epochs: int | None = Field(default=None, gt=0)  # PolicyConfig.epochs; None = its default
    policy_max_seconds: float | None = Field(default=None, gt=0)  # PolicyConfig.max_train_seconds
    policy_config: dict[str, Any] = Field(default_factory=dict)  # further PolicyConfig fields as JSON
    training_max_attempts: int = Field(default=2, gt=0)  # claims of a run whose worker vanished, then failed
    worker_poll_s: float = Field(default=1.0, gt=0)  # how often an idle worker looks for queued runs
    lease_s: float = Field(default=60.0, gt=0)  # a claimed run's lease; renewed every lease_s / 3
    trigger_poll_s: float = Field(default=60.0, gt=0)  # scheduler re-check of the data trigger (ingest checks at once)

    # --- decisions -------------------------------------------------------------------------
    decision_max_reading_age_min: float = Field(default=30.0, gt=0)  # older latest reading -> fallback
    decision_budget_ms: float = Field(default=500.0, gt=0)  # decision budget -> fallback (the route holds it)
    # Loaded champions (control laws) kept per process, least recently used dropped. Each costs a few
    # MB and seconds to load (decisions fall back with model_loading meanwhile), so keep it at least
    # the number of buildings one replica serves.
    champion_cache_size: int = Field(default=64, gt=0)
    # Every this many seconds the champions of the buildings that asked for decisions in the last two
    # hours are looked up (one query) and a new one (a promotion or rollback, made by any process) is
    # loaded in the background, so the next decision serves it. 0: only a decision starts a load.
    champion_refresh_s: float = Field(default=2.0, ge=0)
    # Import torch and load the decision kernel in the background at start-up, so the first champion
    # load of a process builds only its own planner (a fraction of a second instead of seconds).
    serving_warm_up: bool = True
    # Decisions computed at once per process (the rest queue in arrival order): a decision is CPU work
    # under the GIL, and many at once all finish late (docs/benchmarks.md "Decision latency").
    decision_concurrency: int = Field(default=2, gt=0)
    # The decision records are written behind the answers, batched over this many ms (a process
    # killed within it loses the records of what it answered in that time: docs/reliability.md).
    # 0 writes each record before its answer leaves: none lost, for the write's time in every answer
    # (a fraction of a millisecond: docs/benchmarks.md "Measurements behind the design").
    decision_record_delay_ms: float = Field(default=20.0, ge=0)
    # SQLite: the API process checkpoints the WAL in a background thread every this many seconds, so no
    # request's commit pays for copying the WAL into the database (docs/operations.md). 0: each
    # connection checkpoints itself past 1000 WAL pages, inside the commit that crosses them.
    sqlite_checkpoint_s: float = Field(default=1.0, ge=0)

    @field_validator("cors_origins", mode="before")
    @classmethod
    def _split_origins(cls, value: object) -> object:
        if isinstance(value, str):
            return [part.strip() for part in value.split(",") if part.strip()]
        return value

    @field_validator("training_kinds", mode="before")
    @classmethod
    def _split_kinds(cls, value: object) -> object:
        if isinstance(value, str):
            return [part.strip() for part in value.split(",") if part.strip()]
        return value

    @field_validator("training_kinds")
    @classmethod
    def _known_kinds(cls, value: list[str]) -> list[str]:
        unknown = [k for k in value if k not in MODEL_KINDS]
        if unknown or not value or len(set(value)) != len(value):
            raise ValueError(
                f"training_kinds must be distinct names from {', '.join(MODEL_KINDS)}; got {value!r}"
            )
        return value

    @field_validator("database_url")
    @classmethod
    def _psycopg3_driver(cls, value: str) -> str:
        # A bare postgresql:// would make SQLAlchemy look for psycopg2, which is not a dependency.
        for prefix in ("postgresql://", "postgres://"):
            if value.startswith(prefix):
                return "postgresql+psycopg://" + value[len(prefix) :]
        return value

    @model_validator(mode="after")
    def _check(self) -> Settings:
        if self.scheduler_in_process is None:
            self.scheduler_in_process = self.is_sqlite
        token = self.admin_token.get_secret_value()
        weak = _is_weak_token(token)
        if weak and self.env != "development":
            raise ValueError(
                f"MODNN_ADMIN_TOKEN is missing, a placeholder or shorter than {MIN_ADMIN_TOKEN_CHARS} "
                f"characters; refusing to start with MODNN_ENV={self.env}"
            )
        if weak:
            logger.warning("MODNN_ADMIN_TOKEN is a placeholder: acceptable for local development only")
        if self.admin_token_previous is not None:
            previous = self.admin_token_previous.get_secret_value()
            if not previous:
                self.admin_token_previous = None  # MODNN_ADMIN_TOKEN_PREVIOUS= (empty): none
            elif previous == token:
                raise ValueError("MODNN_ADMIN_TOKEN_PREVIOUS is the admin token itself: set the old token, or unset it")
            elif _is_weak_token(previous) and self.env != "development":
                raise ValueError(
                    f"MODNN_ADMIN_TOKEN_PREVIOUS is a placeholder or shorter than {MIN_ADMIN_TOKEN_CHARS} "
                    f"characters; refusing to start with MODNN_ENV={self.env}"
                )
        return self

    @property
    def admin_tokens(self) -> tuple[str, ...]:
        """The admin tokens accepted: MODNN_ADMIN_TOKEN, and MODNN_ADMIN_TOKEN_PREVIOUS during a rotation."""
        token = self.admin_token.get_secret_value()
        if self.admin_token_previous is None:
            return (token,)
        return (token, self.admin_token_previous.get_secret_value())

    @property
    def is_sqlite(self) -> bool:
        """Tell whether the database is SQLite (the embedded, one-process default)."""
        return self.database_url.startswith("sqlite")
