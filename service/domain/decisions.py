"""The 15-minute decision: the champion's control law, or the safe on-off fallback.

``decide`` never raises for a problem of the model or the data: no champion, a
stale or missing reading, missing inputs, an inference error, a non-finite or
out-of-bounds plan, or a policy slower than the budget all give the baseline
on-off rule (0.5 degC band, paper Table 1) with ``source="fallback"`` and the
reason. Only a database failure (503, mapped by the API layer), bad request
input (422) or, for a caller that passed the gateway token's hash, a token no longer
the building's (``TokenRevokedError``, before anything is decided) escape.

Time convention: the decision for ``at`` controls the interval that STARTS at
``at``; the reading that ends at ``at`` is the latest measurement (DESIGN.md).
Every decision served is stored (one row per building and interval; a repeated
request for the same interval replaces it; written behind the answer by
service.domain.recorder), so "which model controlled this building at time T" has an answer.
"""

from __future__ import annotations

import concurrent.futures
import datetime as dt
import gc
import itertools
import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from types import EllipsisType
from typing import Any, NamedTuple
from zoneinfo import ZoneInfo

import numpy as np
from sqlalchemy import Row, bindparam, case, cast, func, literal_column, select, union_all
from sqlalchemy.dialects.postgresql import insert as postgresql_insert
from sqlalchemy.dialects.sqlite import insert as sqlite_insert
from sqlalchemy.orm import Session

from service.control import forecast as fc
from service.control.rules import (
    DEFAULT_AIR_HEAT_CAPACITY_J_M3K,
    airflows_for_powers_m3s,
    baseline_on,
    power_for_airflow_w,
)
from service.domain import buildings as buildings_domain
from service.domain import forecasts as forecasts_domain
from service.domain.errors import ErrorDetail, InvalidInputError
from service.domain.frames import frame_from_columns
from service.domain.lru import LRU
from service.domain.registry import champion_ref, champion_refs
from service.storage.db import begin_write, read_autocommit
from service.storage.driver import DriverStatement, epoch_seconds
from service.storage.models import Building, Decision, ForecastLatest, ModelVersion, Reading

logger = logging.getLogger(__name__)

STEP = dt.timedelta(minutes=15)
OCCUPANCY_LOOKBACK = dt.timedelta(days=14)  # the learned typical day uses the last two weeks
RECENT = dt.timedelta(days=1)  # the readings a decision may use: its history window and yesterday for persistence
# The readings read with the rest (the default model's history); the older ones of RECENT only when
# needed (a longer history, or horizon steps without a forecast, which take yesterday's weather): a
# decision with a whole forecast reads half the rows.
HISTORY_READ = STEP * 48
# The columns a decision reads: the reading's time as epoch seconds, then its numeric columns.
_NUMERIC = ("zone_temp_c", "outdoor_temp_c", "solar_w_m2", "occupancy", "hvac_power_w", "supply_airflow_m3s")
# Read with the readings, in the same statement: the champion's model version id and number (the row
# ChampionCache's registry lookup, champion_ref, reads: at most one per building, a partial unique
# index) as a row of its own (``kind`` 2: id and version in the first two value columns), and the
# horizon's winning forecast points (forecast_latest) as rows of their own (``kind`` 1, the weather in
# the reading columns of the same name, the rest 0). One statement instead of three: each Postgres
# round trip and each SQLAlchemy statement costs a decision a noticeable share of its time. It runs
# on the driver's cursor and comes back as one float array (times as epoch seconds; storage.driver):
# no Row objects, no timestamps parsed, no NULL (numpy converts rows with None slower). Unordered
# (each part comes in its key's order anyway): sorted in numpy, cheaper than SQLite's temporary sort
# trees for ORDER BY.
FORECAST_STEPS_READ = 96  # the horizon read with the readings; a longer model horizon reads the rest apart
# A horizon step that ends at most this long after ``at`` takes its persistence weather from a reading
# older than HISTORY_READ (at - RECENT + the step's end offset <= at - HISTORY_READ).
_OLDER_PERSISTENCE_S = int((RECENT - HISTORY_READ).total_seconds())
_ZERO = literal_column("0.0")
_READINGS_PART = select(
    literal_column("0").label("kind"),
    epoch_seconds(Reading.ts).label("ts_s"),
    *(getattr(Reading, c) for c in _NUMERIC),
).where(Reading.building_id == bindparam("building_id"), Reading.ts > bindparam("since"), Reading.ts <= bindparam("at"))
_OLDER_READINGS = DriverStatement(_READINGS_PART)  # the same columns, for the rest of RECENT
_FORECAST_PART = select(
    literal_column("1"),
    epoch_seconds(ForecastLatest.ts),
    _ZERO,
    ForecastLatest.outdoor_temp_c,
    ForecastLatest.solar_w_m2,
    _ZERO, _ZERO, _ZERO,
).where(*forecasts_domain.LATEST_WEATHER_WHERE)
_CHAMPION_PART = select(
    literal_column("2"), ModelVersion.id, ModelVersion.version, _ZERO, _ZERO, _ZERO, _ZERO, _ZERO
).where(ModelVersion.building_id == bindparam("building_id"), ModelVersion.status == "champion")
# A row (kind 3) if the gateway token (by its hash) is still this building's: the check that lets a
# decision use the building row it cached for the token (GatewayBuildings) without a statement of its own.
# It carries the building's control settings (the operator may change them at any time: the cached row's
# would be stale): mode (1 = mpc), comfort weight, peak price, demand weight, comfort margin.
_TOKEN_PART = select(
    literal_column("3"),
    case((Building.control_mode == "mpc", 1.0), else_=0.0),
    Building.control_comfort_weight, Building.control_peak_price, Building.control_demand_weight,
    Building.control_comfort_margin_c, _ZERO, _ZERO,
).where(Building.id == bindparam("building_id"), Building.gateway_token_hash == bindparam("token_hash"))
_RECENT_READINGS = DriverStatement(union_all(_READINGS_PART, _FORECAST_PART, _CHAMPION_PART, _TOKEN_PART))
# Columns of the array it gives (a reading row's; a champion row has id and version in _TS, _ZONE).
_KIND, _TS, _ZONE, _OUTDOOR, _SOLAR, _OCCUPANCY, _HVAC, _AIRFLOW = range(8)
_COLUMNS = 8


class LatestReading(NamedTuple):
    """What a decision uses of the latest reading (the interval that ends at ``ts``)."""

    ts: dt.datetime
    zone_temp_c: float
    occupancy: float
    supply_airflow_m3s: float


class RecentData(NamedTuple):
    """What a decision reads in its one statement (:func:`read_recent`)."""

    readings: np.ndarray  # (n, 8): the readings of the HISTORY_READ up to ``at``, by time
    points: np.ndarray  # (m, 8): the winning forecast points of the FORECAST_STEPS_READ steps after ``at``
    champion: tuple[int, int] | None  # (model version id, version), as champion_ref reads it
    token_valid: bool  # whether ``token_hash`` is the building's gateway token (False if None was given)
    control: buildings_domain.ControlSettings | None = None  # the building's, read with the token check


def read_recent(
    session: Session, *, building_id: str, at: dt.datetime, token_hash: str | None = None
) -> RecentData:
    """Read what the decision at ``at`` needs, in one statement: the readings and forecast points as
    float arrays (columns ``_KIND`` ... ``_AIRFLOW``, times in epoch seconds), the champion, and
    whether ``token_hash`` still belongs to the building."""
    rows = _RECENT_READINGS.rows(
        session.connection(),
        {"building_id": building_id, "since": at - HISTORY_READ, "at": at, "start": at + STEP,
         "end": at + STEP * (FORECAST_STEPS_READ + 1), "token_hash": token_hash},
    )
    # fromiter over the flattened tuples: a third less than np.array on the list of tuples
    both = np.fromiter(itertools.chain.from_iterable(rows), np.float64, count=len(rows) * _COLUMNS).reshape(
        len(rows), _COLUMNS)
    both = both[np.lexsort((both[:, _TS], both[:, _KIND]))]
    n_readings, n_points, n_champion = (int(i) for i in np.searchsorted(both[:, _KIND], (1.0, 2.0, 3.0)))
    champion = None if n_champion == n_points else (int(both[n_points, _TS]), int(both[n_points, _ZONE]))
    control = None
    if n_champion < len(both):
        t = both[n_champion]
        control = buildings_domain.ControlSettings(
            mode="mpc" if t[_TS] == 1.0 else "policy", comfort_weight=float(t[_ZONE]), peak_price=float(t[_OUTDOOR]),
            demand_weight=float(t[_SOLAR]), comfort_margin_c=float(t[_OCCUPANCY]))
    return RecentData(both[:n_readings], both[n_readings:n_points], champion, n_champion < len(both), control)


class TokenRevokedError(Exception):
    """The gateway token the decision's cached building row was found by is no longer the building's."""


class GatewayBuildings:
    """The building row of each gateway token seen, by the token's hash (least recently used dropped).

    A building row changes only when its token is rotated (its hash with it), so the row found by a
    hash stays right as long as the hash is still the building's; every decision that uses a cached
    row checks that in its one read (``read_recent(token_hash=...)``, a primary-key row of the same
    statement), and a token rotated or a building removed is refused on its next request, as without
    the cache. It saves the decision its authorisation statement (a Postgres round trip).
    """

    def __init__(self, max_entries: int = 4096) -> None:
        self._entries: LRU[str, Any] = LRU(max_entries)
        self.get = self._entries.get  # (token_hash) -> the building row, or None
        self.put = self._entries.put  # (token_hash, building row)
        self.drop = self._entries.drop  # (token_hash): a token no longer valid


class FallbackReason:
    """Why the fallback decided (the ``reason`` field starts with one of these codes)."""

    NO_READINGS = "no_readings"
    STALE_READING = "stale_reading"
    NO_CHAMPION = "no_champion"
    MODEL_UNAVAILABLE = "model_unavailable"
    MODEL_LOADING = "model_loading"
    MISSING_INPUTS = "missing_inputs"
    INFERENCE_ERROR = "inference_error"
    INFERENCE_TIMEOUT = "inference_timeout"
    INVALID_OUTPUT = "invalid_output"


class PlanStep(NamedTuple):
    """One step of the plan: the interval ending at ``timestamp`` (a tuple: 96 per decision, and a
    frozen dataclass's construction is several times dearer)."""

    timestamp: dt.datetime
    supply_airflow_m3s: float
    hvac_power_w: float
    predicted_zone_temp_c: float | None


@dataclass(frozen=True)
class DecisionResult:
    """What the building receives for the interval starting at ``timestamp``."""

    building_id: str
    timestamp: dt.datetime
    valid_until: dt.datetime
    supply_airflow_m3s: float
    setpoint_c: float
    hvac_power_w: float
    source: str  # "policy" | "fallback"
    model_version: int | None
    reason: str
    plan: list[PlanStep] = field(default_factory=list)


@dataclass(frozen=True)
class HorizonInputs:
    """Everything the control law sees for one decision (horizon arrays are (K,))."""

    history: object  # ReadingsFrame of the measured history ending at ``at``
    outdoor_temp_c: np.ndarray
    solar_w_m2: np.ndarray
    occupancy: np.ndarray  # expected occupancy fraction per step (0..1)
    comfort_upper_c: np.ndarray  # active upper bound per step, degC
    price: np.ndarray  # relative energy price per step
    forecast_source: str  # "forecast" | "persistence" | "mixed"
    ends: list[dt.datetime]  # the steps' interval ends (fc.horizon_timestamps)
    peak: np.ndarray | None = None  # bool per step: inside the peak window
    control: buildings_domain.ControlSettings = field(default_factory=buildings_domain.ControlSettings)
    comfort: buildings_domain.ComfortBand = field(default_factory=buildings_domain.ComfortBand)
    hvac: buildings_domain.HvacLimits = field(default_factory=buildings_domain.HvacLimits)


def loading_reason(version: int) -> str:
    """The fallback reason while champion ``version`` is being loaded into this process."""
    return f"{FallbackReason.MODEL_LOADING}: champion v{version} is being loaded"


class Controller:
    """A loaded champion: its version and a ``plan(inputs) -> (hvac_power_w (K,), zone_temp_c (K,))``.

    ``mpc_plan``: the same for the exact MPC on the champion's model (None if the model is not affine);
    :meth:`plan_for` serves the one the building's control mode asks for.
    """

    def __init__(
        self,
        *,
        version: int,
        history_steps: int,
        horizon_steps: int,
        plan: Callable[[HorizonInputs], tuple[np.ndarray, np.ndarray]],
        air_heat_capacity_j_m3k: float = DEFAULT_AIR_HEAT_CAPACITY_J_M3K,
        mpc_plan: Callable[[HorizonInputs], tuple[np.ndarray, np.ndarray]] | None = None,
    ) -> None:
        self.version = version
        self.history_steps = history_steps
        self.horizon_steps = horizon_steps
        self.plan = plan
        self.mpc_plan = mpc_plan
        # rho * cp of the building's supply air the control law was trained with (estimated from its
        # readings): the plan's power -> airflow conversion must use the same, or every step under-delivers.
        self.air_heat_capacity_j_m3k = air_heat_capacity_j_m3k

    def plan_for(self, inputs: HorizonInputs) -> tuple[np.ndarray, np.ndarray, str]:
        """(hvac_power_w, zone_temp_c, what planned): the MPC when the building asks for it and the model
        allows it, else the control law."""
        if inputs.control.mode == "mpc" and self.mpc_plan is not None:
            return (*self.mpc_plan(inputs), "MPC")
        return (*self.plan(inputs), "control law")


class ChampionCache:
    """Per-process cache of loaded champions, keyed by model version.

    Each decision asks the database for the champion's version (one indexed row);
    the artifact is loaded only when that version is new to this process, so a
    promotion made by another replica is served from the next decision on. Loading
    (torch import, artifact decode: up to seconds on a busy machine) runs in a background
    thread. The decision that starts a load waits for it at most ``first_wait_s`` (a load
    from numba's warm cache may make it); while a load is in progress every other decision
    answers ``model_loading`` at once, so the fallback costs no more than a decision.
    :meth:`refresh` (run every ``champion_refresh_s`` by the app) starts the loads of new
    champions of the buildings that asked for decisions, so a promotion, made in this
    process or another, is served within a refresh period and a load. A version that
    fails to load is remembered as failed for ``retry_s`` so a corrupt artifact costs one
    load attempt, not one per request.
    """

    def __init__(
        self,
        *,
        lookup: Callable[[Session, str], tuple[int, int] | None],
        loader: Callable[[int], Controller],
        max_entries: int = 64,
        retry_s: float = 60.0,
        first_wait_s: float = 0.03,
        watch_s: float = 7200.0,
    ) -> None:
        self._lookup = lookup  # (session, building_id) -> (model_version_id, version) | None
        self._loader = loader  # (model_version_id) -> Controller, with a session of its own
        self._entries: LRU[int, Controller] = LRU(max_entries)
        self._failed: dict[int, tuple[float, str]] = {}
        self._loading: dict[int, concurrent.futures.Future[Controller | None]] = {}
        self._lock = threading.Lock()
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="modnn-load")
        self._retry_s = retry_s
        self._first_wait_s = first_wait_s
        self._watch_s = watch_s  # a building is refreshed while it asked for a decision this recently
        self._asked: dict[str, float] = {}  # building id -> monotonic time of its latest champion lookup
        # The lookup is the registry's champion row: a caller that has read that row already (the
        # decision, with its readings) may hand it over instead of a second query (``champion(found=)``).
        self.reads_registry = lookup is champion_ref

    def champion(
        self,
        session: Session,
        building_id: str,
        *,
        wait_s: float = 10.0,
        found: tuple[int, int] | None | EllipsisType = ...,
        on_wait: Callable[[int], object] | None = None,
    ) -> tuple[Controller | None, str | None]:
        """Return (controller, None), or (None, fallback reason) when there is none usable within ``wait_s``.

        ``found``: the champion's (model version id, version) or None, as ``champion_ref`` read it in
        this transaction; only when :attr:`reads_registry` (otherwise, and by default, the lookup runs).
        ``on_wait(version)``: called before waiting for a champion that is being loaded.
        """
        if found is ... or not self.reads_registry:
            found = self._lookup(session, building_id)
        if found is None:
            return None, f"{FallbackReason.NO_CHAMPION}: no model has passed the gate for this building yet"
        mv_id, version = found
        now = time.monotonic()
        with self._lock:
            self._asked[building_id] = now
            hit = self._entries.get(mv_id)
            if hit is not None:
                return hit, None
            failed = self._failed.get(mv_id)
            if failed is not None and now - failed[0] < self._retry_s:
                return None, failed[1]
            future = self._loading.get(mv_id)
            if future is None:
                future = self._pool.submit(self._load, mv_id, version, building_id)
                self._loading[mv_id] = future
                wait_s = min(wait_s, self._first_wait_s)
            else:
                wait_s = 0.0  # another decision started the load: the fallback is known now
        if not future.done():
            if wait_s <= 0.0:
                return None, loading_reason(version)
            if on_wait is not None:
                on_wait(version)
        try:
            controller = future.result(timeout=max(wait_s, 0.0))
        except concurrent.futures.TimeoutError:
            return None, loading_reason(version)
        if controller is None:
            with self._lock:
                return None, self._failed[mv_id][1]
        return controller, None

    def watched(self) -> list[str]:
        """The buildings that asked for a champion within ``watch_s`` (the others are forgotten)."""
        horizon = time.monotonic() - self._watch_s
        with self._lock:
            for building_id in [b for b, t in self._asked.items() if t < horizon]:
                del self._asked[building_id]
            return list(self._asked)

    def refresh(self, session: Session) -> list[int]:
        """Start loading the champions of the watched buildings that are not loaded (a promotion or a
        rollback since their last decision); return the model version ids whose load was started.

        One query for all of them (``refs`` of the registry); loads run in the background thread."""
        building_ids = self.watched()
        if not building_ids:
            return []
        if self.reads_registry:
            refs = champion_refs(session, building_ids)
        else:
            refs = {b: ref for b in building_ids if (ref := self._lookup(session, b)) is not None}
        started: list[int] = []
        now = time.monotonic()
        with self._lock:
            for building_id, (mv_id, version) in refs.items():
                if self._entries.get(mv_id) is not None or mv_id in self._loading:
                    continue
                failed = self._failed.get(mv_id)
                if failed is not None and now - failed[0] < self._retry_s:
                    continue
                self._loading[mv_id] = self._pool.submit(self._load, mv_id, version, building_id)
                started.append(mv_id)
        return started

    def _load(self, mv_id: int, version: int, building_id: str) -> Controller | None:
        try:
            controller = self._loader(mv_id)
        except Exception as exc:  # a corrupt or incompatible artifact must not take the endpoint down
            reason = f"{FallbackReason.MODEL_UNAVAILABLE}: champion v{version} could not be loaded ({exc})"
            logger.exception("champion v%s of building %s failed to load", version, building_id)
            with self._lock:
                self._failed[mv_id] = (time.monotonic(), reason)
                self._loading.pop(mv_id, None)
            return None
        with self._lock:
            self._entries.put(mv_id, controller)
            self._loading.pop(mv_id, None)
        return controller


def warm_up_serving() -> None:
    """Import what a champion load needs (torch, the control law, the MPC) and compile the decision
    kernels (or load them from numba's cache), once per process: the process-wide part of the first
    load, paid at start-up instead of by the first champion (a load then builds only the champion's
    own planner)."""
    try:
        import torch

        torch.set_num_threads(1)  # as load_controller (docs/benchmarks.md "Inside the control law's plan")
        from service.ml import mpc_planner, policy, serving  # noqa: F401

        serving.warm_up()
    except Exception:  # the load itself will say what is wrong, per champion
        logger.warning("serving warm-up failed", exc_info=True)
    # Once per process: the ~300k objects of torch, numba and the app, alive as long as it is, out of the
    # collector's reach, so a full collection scans only what came after (8 ms instead of 100-400 ms on
    # a loaded 2-core machine, a pause of whichever thread triggers it; a champion's load triggers one).
    global _FROZEN
    with _FREEZE_LOCK:
        if not _FROZEN:
            gc.collect()
            gc.freeze()
            _FROZEN = True


_FREEZE_LOCK = threading.Lock()
_FROZEN = False


class ChampionRefresher:
    """A daemon thread that runs :meth:`ChampionCache.refresh` every ``period_s`` seconds (0: none) on
    the cache ``cache()`` gives (the app's current one).

    A failed refresh (the database away) is logged and retried at the next period; it never stops
    the thread or touches the decisions, which look their champion up themselves."""

    def __init__(self, cache: Callable[[], ChampionCache], sessionmaker: Callable[[], Session], period_s: float) -> None:
        self._cache = cache
        self._sessionmaker = sessionmaker
        self._period_s = period_s
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        if self._period_s <= 0 or self._thread is not None:
            return
        self._thread = threading.Thread(target=self._run, name="modnn-champion-refresh", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)

    def _run(self) -> None:
        failing = False
        while not self._stop.wait(self._period_s):
            try:
                with self._sessionmaker() as session:
                    started = self._cache().refresh(session)
                if started:
                    logger.info("loading new champion(s) %s in the background", started)
                failing = False
            except Exception:
                if not failing:  # once per outage, not every period
                    logger.warning("champion refresh failed; retrying every %.0f s", self._period_s, exc_info=True)
                failing = True


class TypicalDayCache:
    """The learned typical day of occupancy per building, recomputed once per local day.

    It reads two weeks of (ts, occupancy) once a day instead of on every decision.
    """

    def __init__(self, max_entries: int = 1024) -> None:
        self._entries: LRU[tuple[str, dt.date], np.ndarray] = LRU(max_entries)

    def get(self, session: Session, *, building_id: str, tz: ZoneInfo, at: dt.datetime) -> np.ndarray:
        """Return the (96,) probability of occupancy per local slot, from the readings before ``at``."""
        key = (building_id, at.astimezone(tz).date())
        hit = self._entries.get(key)
        if hit is not None:
            return hit
        rows = session.execute(
            select(Reading.ts, Reading.occupancy).where(
                Reading.building_id == building_id, Reading.ts > at - OCCUPANCY_LOOKBACK, Reading.ts <= at
            )
        ).all()
        slots = np.array([fc.slot_of_interval_end(ts, tz) for ts, _ in rows], dtype=int)
        prob = fc.typical_day_occupancy(slots, np.array([occ for _, occ in rows], dtype=float))
        self._entries.put(key, prob)
        return prob


class DecisionRace:
    """The hand-over between the thread that decides and the event loop that holds the budget.

    A decision runs in ONE thread-pool call, the control law included: handing the plan to an
    inference pool and waiting for it there would cost more than the plan (waking a thread on an
    idle vCPU; docs/benchmarks.md "Measurements behind the design"). So the
    budget is kept from outside: the route waits at most ``decision_budget_ms`` for the thread, then
    :meth:`expire`s the race. The thread :meth:`offer`s the fallback it would serve as soon as it has
    the latest reading. Expired after the offer: the loop answers with that fallback at once. Expired
    before it (the thread still reading the database, which has no budget): the loop waits, and the
    thread, at its offer, learns the budget is gone and answers with the fallback without planning.
    When done, the thread :meth:`finish`es and gets back what was served (its own result, or the
    fallback the loop took), which is what it records. Exactly one answer is served, and stored.
    """

    __slots__ = ("_fallback", "_lock", "_state")

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._fallback: DecisionResult | None = None
        self._state = "running"  # -> "done" (the thread answered) | "expired" (the budget ran out)

    def offer(self, fallback: DecisionResult) -> bool:
        """The deciding thread: the answer if the budget runs out from now on (it replaces an earlier
        offer, so the reason says what the thread was doing). False: the budget has run out, so the
        fallback already offered, else this one, is the answer now (the loop is waiting for it)."""
        with self._lock:
            if self._state == "running" or self._fallback is None:
                self._fallback = fallback
            return self._state == "running"

    def expire(self) -> DecisionResult | None:
        """The loop, at the budget: the offered fallback, now the answer; None if the thread has
        answered or has not offered one yet (then the loop waits for the thread's answer)."""
        with self._lock:
            if self._state != "running":
                return None
            self._state = "expired"
            return self._fallback

    def finish(self, result: DecisionResult) -> DecisionResult:
        """The deciding thread, done: return what was served, ``result`` or the fallback the loop took."""
        with self._lock:
            if self._state == "expired" and self._fallback is not None:
                return self._fallback
            self._state = "done"
            return result

    @property
    def expired(self) -> bool:
        """Whether the budget has run out (the fallback is, or is about to be, the answer)."""
        return self._state == "expired"


# The share of the budget the deciding thread may wait for a champion that is loading: it answers
# ``model_loading`` itself, before the loop's budget would answer ``inference_timeout``.
_LOAD_WAIT_SHARE = 0.8


def check_decision_time(at: dt.datetime) -> dt.datetime:
    """Validate ``at``: timezone-aware and on the 15-minute grid; return it in UTC."""
    if at.tzinfo is None or at.utcoffset() is None:
        raise InvalidInputError(
            "at must be timezone-aware", [ErrorDetail(field="at", reason="timestamp has no UTC offset")]
        )
    if at.timestamp() % STEP.total_seconds() != 0:
        raise InvalidInputError(
            "at must be on the 15-minute grid",
            [ErrorDetail(field="at", reason=f"{at.isoformat()} is not a multiple of 15 minutes")],
        )
    return at.astimezone(dt.UTC)


def _fallback(
    *, building: Building, at: dt.datetime, latest: LatestReading | None, setpoint_c: float, reason: str
) -> DecisionResult:
    """Apply the baseline on-off rule to the latest reading (hold the state inside the band)."""
    hvac = _settings_of(building).hvac
    if latest is None:
        # Nothing measured: cooling at full flow is the safe side for comfort in a cooling season,
        # but with no temperature at all we cannot know; hold the minimum and say so.
        on = False
        zone = math.nan
    else:
        zone = latest.zone_temp_c
        on = baseline_on(zone_temp_c=zone, setpoint_c=setpoint_c, was_on=latest.supply_airflow_m3s > 1e-6)
    airflow = hvac.airflow_max_m3s if on else hvac.airflow_min_m3s
    power = power_for_airflow_w(airflow_m3s=airflow, zone_temp_c=zone, supply_temp_c=hvac.supply_air_temp_c)
    if not math.isfinite(power):
        power = 0.0
    return DecisionResult(
        building_id=building.id,
        timestamp=at,
        valid_until=at + STEP,
        supply_airflow_m3s=airflow,
        setpoint_c=setpoint_c,
        hvac_power_w=power,
        source="fallback",
        model_version=None,
        reason=reason,
        plan=[PlanStep(timestamp=at + STEP, supply_airflow_m3s=airflow, hvac_power_w=power, predicted_zone_temp_c=None)],
    )


class _BuildingSettings(NamedTuple):
    comfort: buildings_domain.ComfortBand
    hvac: buildings_domain.HvacLimits
    peak: buildings_domain.PeakWindow


_SETTINGS: dict[int, tuple[Any, _BuildingSettings]] = {}
_SETTINGS_MAX = 4096


def _settings_of(building: Any) -> _BuildingSettings:
    """The building's comfort band, HVAC limits and peak window; for a plain row (immutable: what the
    decisions get, the gateway's cached one among them) built once per row, not per use."""
    hit = _SETTINGS.get(id(building))
    if hit is not None and hit[0] is building:
        return hit[1]
    value = _BuildingSettings(buildings_domain.comfort_of(building), buildings_domain.hvac_of(building),
                              buildings_domain.peak_of(building))
    # An ORM object may change, a row may not; the entry keeps the row alive, so its id stays its own.
    if isinstance(building, Row):
        if len(_SETTINGS) >= _SETTINGS_MAX:
            _SETTINGS.clear()
        _SETTINGS[id(building)] = (building, value)
    return value


def _active_setpoint(building: Building, latest: LatestReading | None) -> float:
    comfort = _settings_of(building).comfort
    occupied = latest is None or latest.occupancy > 0.0  # unknown: assume someone is home
    return comfort.occupied_upper_c if occupied else comfort.unoccupied_upper_c


def _horizon_inputs(
    session: Session,
    *,
    building: Building,
    at: dt.datetime,
    readings: np.ndarray,
    occupancy_prob: np.ndarray,
    history_steps: int,
    horizon_steps: int,
    points: np.ndarray | None = None,
    control: buildings_domain.ControlSettings | None = None,
) -> HorizonInputs | str:
    """Assemble the control law's inputs, or return a fallback reason if something is missing.

    ``readings``, ``points``: the arrays of :func:`read_recent`; ``points`` the winning forecast points of
    the first ``FORECAST_STEPS_READ`` steps after ``at``; None: read the horizon here. ``control``: the
    building's control settings as read with the readings (None: the building row's).
    """
    control = control if control is not None else buildings_domain.control_of(building)
    tz = ZoneInfo(building.timezone)
    ends = fc.horizon_timestamps(at, horizon_steps)
    at_s = int(at.timestamp())
    step_s = int(STEP.total_seconds())

    # Weather: the latest forecast issue per step, else the documented persistence forecast.
    if points is None or horizon_steps > FORECAST_STEPS_READ:
        rows = forecasts_domain.winning_weather(session, building_id=building.id, start=ends[0], end=ends[-1] + STEP)
        points = np.zeros((len(rows), _COLUMNS))
        points[:, _TS] = [p.ts.timestamp() for p in rows]
        points[:, _OUTDOOR] = [p.outdoor_temp_c for p in rows]
        points[:, _SOLAR] = [p.solar_w_m2 for p in rows]
    offset = points[:, _TS] - at_s
    k = (offset // step_s).astype(np.int64) - 1
    hit = (k >= 0) & (k < horizon_steps) & (offset == (k + 1) * step_s)
    covered = int(hit.sum())
    source = "forecast" if covered == len(ends) else ("persistence" if covered == 0 else "mixed")
    # A step without a forecast takes the reading that ended RECENT before it (yesterday's weather):
    # for the horizon's later steps that reading is within HISTORY_READ, read already. An hourly issue
    # of 96 points leaves only the last one to three steps without a forecast.
    older_needed = history_steps > HISTORY_READ // STEP
    if covered < horizon_steps and not older_needed:
        uncovered = np.ones(horizon_steps, dtype=bool)
        uncovered[k[hit]] = False
        first_uncovered = int(np.argmax(uncovered))
        older_needed = (first_uncovered + 1) * step_s <= _OLDER_PERSISTENCE_S
    if older_needed:
        # The rest of RECENT: yesterday's weather for the earlier steps without a forecast, a longer history.
        older = _OLDER_READINGS.rows(session.connection(), {"building_id": building.id, "since": at - RECENT,
                                                            "at": at - HISTORY_READ})
        if older:
            readings = np.concatenate([np.array(sorted(older), dtype=np.float64), readings])

    n_hist = min(history_steps, len(readings))
    secs = readings[:, _TS].astype(np.int64)
    values = {c: readings[:, _ZONE + i] for i, c in enumerate(_NUMERIC)}
    if n_hist < history_steps or int(secs[-1] - secs[-n_hist]) != step_s * (history_steps - 1):
        return (
            f"{FallbackReason.MISSING_INPUTS}: the model needs {history_steps} contiguous readings "
            f"ending at {at.isoformat()}"
        )
    history = frame_from_columns(secs[-n_hist:], tz, {c: v[-n_hist:] for c, v in values.items()})
    if covered < horizon_steps:
        temp, solar = fc.persistence_from_arrays(at_s, secs, values["outdoor_temp_c"], values["solar_w_m2"], horizon_steps)
    else:
        temp, solar = np.empty(horizon_steps), np.empty(horizon_steps)
    temp[k[hit]] = points[hit, _OUTDOOR]
    solar[k[hit]] = points[hit, _SOLAR]

    # Occupancy: a learned typical day over the lookback, conservative about arrivals.
    prob = occupancy_prob
    settings = _settings_of(building)
    peak = settings.peak
    ends_s = at_s + step_s * np.arange(1, horizon_steps + 1, dtype=np.int64)
    horizon_slots, in_peak = fc.horizon_calendar(ends_s, tz, peak_start=peak.start, peak_end=peak.end,
                                                 peak_price=1.0, offpeak_price=0.0)
    in_peak = in_peak > 0.5
    price = np.where(in_peak, control.peak_price, 1.0)
    mask = fc.occupied_mask(prob, horizon_slots)
    comfort = settings.comfort
    upper = fc.comfort_upper_c(mask, occupied_upper_c=comfort.occupied_upper_c, unoccupied_upper_c=comfort.unoccupied_upper_c)
    occupancy = prob[horizon_slots]
    occupancy = np.where(np.isnan(occupancy), 1.0, occupancy)  # expected occupancy, for the internal gains
    return HorizonInputs(
        history=history,
        outdoor_temp_c=temp,
        solar_w_m2=solar,
        occupancy=np.clip(occupancy, 0.0, 1.0),
        comfort_upper_c=upper,
        price=price,
        forecast_source=source,
        ends=ends,
        peak=in_peak,
        control=control,
        comfort=comfort,
        hvac=settings.hvac,
    )


def decide(
    session: Session,
    *,
    building: Building,
    at: dt.datetime,
    cache: ChampionCache,
    typical_days: TypicalDayCache,
    max_reading_age: dt.timedelta,
    budget_s: float,
    race: DecisionRace,
    token_hash: str | None = None,
) -> DecisionResult:
    """Decide the interval starting at ``at`` (UTC), falling back to the on-off rule when needed.

    The control law runs in the calling thread. The budget is the caller's to hold with ``race``
    (the API route answers with the offered fallback when it runs out); ``budget_s`` bounds the wait
    for a champion that is loading, to ``_LOAD_WAIT_SHARE`` of it. ``token_hash``: the gateway token
    ``building`` was taken from a cache for; :class:`TokenRevokedError` if it is no longer the
    building's (checked in the decision's read, before anything is decided).
    """
    deadline = time.monotonic() + budget_s * _LOAD_WAIT_SHARE
    # One statement: the readings with the champion row, then the horizon's forecasts (read_recent).
    readings, points, champion, token_valid, control = read_recent(session, building_id=building.id, at=at,
                                                                   token_hash=token_hash)
    if token_hash is not None and not token_valid:
        raise TokenRevokedError(building.id)
    last = readings[-1] if len(readings) else None
    latest = None if last is None else LatestReading(
        ts=dt.datetime.fromtimestamp(int(last[_TS]), dt.UTC), zone_temp_c=float(last[_ZONE]),
        occupancy=float(last[_OCCUPANCY]), supply_airflow_m3s=float(last[_AIRFLOW]),
    )
    setpoint = _active_setpoint(building, latest)

    def fallback(reason: str) -> DecisionResult:
        return _fallback(building=building, at=at, latest=latest, setpoint_c=setpoint, reason=reason)

    if latest is None:
        return fallback(f"{FallbackReason.NO_READINGS}: no reading in the day before {at.isoformat()}")
    timeout = fallback(f"{FallbackReason.INFERENCE_TIMEOUT}: no plan of the control law within {budget_s * 1000:.0f} ms")
    if not race.offer(timeout):
        return timeout  # the budget ran out while the database was read: no plan now
    age = at - latest.ts
    if age > max_reading_age:
        return fallback(
            f"{FallbackReason.STALE_READING}: the latest reading ({latest.ts.isoformat()}) is "
            f"{age.total_seconds() / 60:.0f} min old (limit {max_reading_age.total_seconds() / 60:.0f} min)"
        )
    waited: list[int] = []

    def loading(version: int) -> None:  # the budget may run out during the load: then that is the reason
        waited.append(version)
        race.offer(fallback(loading_reason(version)))

    controller, why = cache.champion(
        session, building.id, wait_s=deadline - time.monotonic(), found=champion, on_wait=loading
    )
    if controller is None:
        return fallback(why or FallbackReason.NO_CHAMPION)
    if waited and not race.offer(timeout):  # loaded, but past the budget: no plan now
        return timeout
    if latest.ts != at:
        # The policy is trained on contiguous history ending at the decision point.
        return fallback(f"{FallbackReason.MISSING_INPUTS}: the reading ending at {at.isoformat()} has not arrived")
    inputs = _horizon_inputs(
        session,
        building=building,
        at=at,
        readings=readings,
        occupancy_prob=typical_days.get(session, building_id=building.id, tz=ZoneInfo(building.timezone), at=at),
        history_steps=controller.history_steps,
        horizon_steps=controller.horizon_steps,
        points=points,
        control=control,
    )
    if isinstance(inputs, str):
        return fallback(inputs)

    if race.expired:
        return timeout  # the loop has answered with it: no plan now
    try:
        power_w, temp_c, planned_by = controller.plan_for(inputs)
    except Exception as exc:
        logger.exception("inference failed for building %s", building.id)
        return fallback(f"{FallbackReason.INFERENCE_ERROR}: {type(exc).__name__}: {exc}")

    hvac = inputs.hvac
    power_w = np.asarray(power_w, dtype=float)
    temp_c = np.asarray(temp_c, dtype=float)
    k = controller.horizon_steps
    if power_w.shape != (k,) or temp_c.shape != (k,) or not (np.isfinite(power_w).all() and np.isfinite(temp_c).all()):
        return fallback(f"{FallbackReason.INVALID_OUTPUT}: the plan is not {k} finite steps")
    max_cooling_w = -power_for_airflow_w(
        airflow_m3s=hvac.airflow_max_m3s, zone_temp_c=max(latest.zone_temp_c, hvac.supply_air_temp_c + 15.0),
        supply_temp_c=hvac.supply_air_temp_c,
    )
    if (power_w > 1e-6).any() or (power_w < -max_cooling_w * 1.5).any():
        return fallback(f"{FallbackReason.INVALID_OUTPUT}: planned power outside the actuator's range")

    ends = inputs.ends
    zone_before = np.concatenate([[latest.zone_temp_c], temp_c[:-1]])  # zone temp at each step's start
    airflow = airflows_for_powers_m3s(
        power_w,
        zone_before,
        supply_temp_c=hvac.supply_air_temp_c,
        airflow_min_m3s=hvac.airflow_min_m3s,
        airflow_max_m3s=hvac.airflow_max_m3s,
        heat_capacity_j_m3k=controller.air_heat_capacity_j_m3k,
    )
    # map over the columns: positional construction, no loop in Python (96 keyword constructions: ~0.1 ms)
    plan = list(map(PlanStep, ends, airflow.tolist(), power_w.tolist(), temp_c.tolist()))
    first = plan[0]
    return DecisionResult(
        building_id=building.id,
        timestamp=at,
        valid_until=at + STEP,
        supply_airflow_m3s=first.supply_airflow_m3s,
        setpoint_c=float(inputs.comfort_upper_c[0]),
        hvac_power_w=power_for_airflow_w(
            airflow_m3s=first.supply_airflow_m3s, zone_temp_c=latest.zone_temp_c, supply_temp_c=hvac.supply_air_temp_c,
            heat_capacity_j_m3k=controller.air_heat_capacity_j_m3k,
        ),
        source="policy",
        model_version=controller.version,
        reason=f"champion v{controller.version} {planned_by} (weather: {inputs.forecast_source})",
        plan=plan,
    )


def record_many(session: Session, served: Sequence[tuple[DecisionResult, dt.datetime]]) -> None:
    """Store decisions served, each with the time it was served, in one transaction, and commit.

    One upsert (INSERT ... ON CONFLICT DO UPDATE) per decision (a later answer for the same interval
    replaces an earlier one), so concurrent writers cannot collide on the primary key (a
    delete-then-insert did, on Postgres, under 16 clients).
    """
    if not served:
        return
    # A session that already read in a deferred transaction would fail at once on SQLite with "database
    # is locked" while another writer (the training worker) holds the lock, instead of waiting on the
    # busy timeout. begin_write starts a fresh BEGIN IMMEDIATE that queues.
    begin_write(session)
    latest: dict[tuple[str, dt.datetime], dict[str, Any]] = {}
    for decision, served_at in served:
        latest[(decision.building_id, decision.timestamp)] = {
            "building_id": decision.building_id,
            "ts": decision.timestamp,
            "served_at": served_at,
            "source": decision.source,
            "model_version": decision.model_version,
            "supply_airflow_m3s": decision.supply_airflow_m3s,
            "setpoint_c": decision.setpoint_c,
            "hvac_power_w": decision.hvac_power_w,
            "reason": decision.reason[:500],
        }
    dialect = session.get_bind().dialect.name
    # On Postgres the upsert itself turns synchronous_commit off for its transaction (set_config(...,
    # true) in its SELECT; no SET LOCAL round trip): the commit does not wait for the WAL flush (on a
    # slow disk, half a decision's time). The same durability as the SQLite default
    # (WAL with synchronous=NORMAL): a server crash or power loss may lose the last few hundred ms of
    # decision records (the building got its answer), never corrupt; every other write stays synchronous.
    session.execute(_upsert_statement(dialect), list(latest.values()))
    session.commit()


def begin_decision(session: Session) -> None:
    """Start a decision's session as reads in autocommit (``storage.db.read_autocommit``): no BEGIN and
    ROLLBACK around its reads (on Postgres three round trips fewer, on SQLite two statements). The reads
    then see committed data statement by statement, which a decision does not mind: the readings, the
    champion and the horizon's forecasts come in one statement. Its record is written by the recorder,
    in a session of its own."""
    read_autocommit(session)


_DECISION_VALUES = (
    "building_id", "ts", "served_at", "source", "model_version", "supply_airflow_m3s", "setpoint_c", "hvac_power_w",
    "reason",
)
_UPSERTS: dict[str, Any] = {}


def _upsert_statement(dialect: str) -> Any:
    """The decision upsert with bound parameters, built once per dialect (building it per request with
    ``.values(...)`` and ``excluded`` is SQLAlchemy construction in every decision)."""
    stmt = _UPSERTS.get(dialect)
    if stmt is None:
        table = Decision.__table__
        if dialect == "postgresql":
            # INSERT ... SELECT <the values> FROM (SELECT set_config('synchronous_commit', 'off', true)):
            # the setting holds for this statement's transaction only (tests/decisions/test_record.py).
            async_commit = select(func.set_config("synchronous_commit", "off", True).label("async_commit")).subquery()
            values = select(*(cast(bindparam(k, type_=table.c[k].type), table.c[k].type) for k in _DECISION_VALUES))
            base = postgresql_insert(table).from_select(list(_DECISION_VALUES), values.select_from(async_commit))
        else:
            base = sqlite_insert(table)
        stmt = _UPSERTS[dialect] = base.on_conflict_do_update(
            index_elements=[Decision.building_id, Decision.ts],
            set_={k: base.excluded[k] for k in _DECISION_VALUES if k not in ("building_id", "ts")},
        )
    return stmt


def get_all(
    session: Session, *, building_id: str, start: dt.datetime | None = None, end: dt.datetime | None = None, limit: int = 1000
) -> list[Decision]:
    """Return stored decisions with ``start <= ts < end``, ordered by time."""
    q = select(Decision).where(Decision.building_id == building_id)
    if start is not None:
        q = q.where(Decision.ts >= start)
    if end is not None:
        q = q.where(Decision.ts < end)
    return list(session.scalars(q.order_by(Decision.ts).limit(limit)))


def load_controller(session: Session, model_version_id: int) -> Controller:
    """Rebuild the champion's control law (with its frozen model) from the policy artifact in the database."""
    import torch

    from service.ml.policy import load_policy

    # One intra-op thread: a batch-1 plan is a chain of tiny ops that a second thread does not speed up,
    # concurrent decisions already run plans side by side, and an op waiting for its second OpenMP thread
    # on a loaded machine stalls (docs/benchmarks.md "Inside the control law's plan"). The planner also
    # sets it in each thread that plans (service.ml.serving:
    # torch's setting does not reach threads that already ran an op); this sets the process default.
    torch.set_num_threads(1)
    mv = session.get(ModelVersion, model_version_id)
    if mv is None:
        raise LookupError(f"model version {model_version_id} vanished")
    if mv.policy_artifact is None:
        raise ValueError(f"v{mv.version} has no control law")
    return make_controller(load_policy(mv.policy_artifact), version=mv.version)


def make_controller(policy: Any, *, version: int, planner: Any = None) -> Controller:
    """The Controller serving ``policy`` (a TrainedPolicy) through its fast path (service.ml.serving).

    ``planner``: a ServingPlanner of that policy already built (tests); by default one is built here,
    once per loaded champion: frozen copies, merged GRUs, cached envelope responses, checked against
    the reference model at load.
    """
    from service.control.mpc import MpcWeights
    from service.ml.mpc_planner import MpcPlanner, NotAffineError
    from service.ml.serving import ServingPlanner

    planner = planner if planner is not None else ServingPlanner(policy)
    cfg = policy.config

    def plan(inputs: HorizonInputs) -> tuple[np.ndarray, np.ndarray]:
        # The control law sees the prices it was trained with (its own peak price), whatever the building's.
        price = inputs.price if inputs.peak is None else np.where(inputs.peak, cfg.peak_price, 1.0)
        return planner.plan(
            inputs.history,  # type: ignore[arg-type]
            outdoor_temp_c=inputs.outdoor_temp_c,
            solar_w_m2=inputs.solar_w_m2,
            occupancy=inputs.occupancy,
            upper_c=inputs.comfort_upper_c,
            price=price,
        )

    try:
        mpc_planner: MpcPlanner | None = MpcPlanner(planner)
    except NotAffineError as err:
        logger.info("champion v%s serves its control law only: %s", version, err)
        mpc_planner = None

    def mpc_plan(inputs: HorizonInputs) -> tuple[np.ndarray, np.ndarray]:
        assert mpc_planner is not None
        c, band, hvac = inputs.control, inputs.comfort, inputs.hvac
        weights = MpcWeights(comfort_weight=c.comfort_weight, demand_weight=c.demand_weight,
                             comfort_margin_c=c.comfort_margin_c, cop=cfg.cop)
        result = mpc_planner.plan(
            inputs.history,  # type: ignore[arg-type]
            weights=weights,
            outdoor_temp_c=inputs.outdoor_temp_c,
            solar_w_m2=inputs.solar_w_m2,
            occupancy=inputs.occupancy,
            occupied_upper_c=band.occupied_upper_c,
            unoccupied_upper_c=band.unoccupied_upper_c,
            lower_c=band.occupied_lower_c,
            price=inputs.price,
            peak=inputs.peak if inputs.peak is not None else inputs.price > 1.0,
            supply_temp_c=hvac.supply_air_temp_c,
            airflow_max_m3s=hvac.airflow_max_m3s,
            air_heat_capacity_j_m3k=policy.air_heat_capacity_j_m3k,
        )
        return result.hvac_power_w, result.temp_c

    return Controller(
        version=version,
        history_steps=planner.history_steps,
        horizon_steps=planner.horizon_steps,
        plan=plan,
        air_heat_capacity_j_m3k=policy.air_heat_capacity_j_m3k,
        mpc_plan=mpc_plan if mpc_planner is not None else None,
    )


def make_champion_cache(sessionmaker: Callable[[], Session], *, max_entries: int = 64) -> ChampionCache:
    """Create the process's champion cache backed by the registry's tables (loads use their own session).

    ``max_entries``: loaded champions kept (MODNN_CHAMPION_CACHE_SIZE). The decision that starts a load
    does not wait for it: a real load (the planner and its checks against the reference) takes 0.1-0.5 s,
    so a wait would only delay that decision's ``model_loading`` fallback.
    """

    def loader(model_version_id: int) -> Controller:
        with sessionmaker() as session:
            return load_controller(session, model_version_id)

    return ChampionCache(lookup=champion_ref, loader=loader, max_entries=max_entries, first_wait_s=0.0)
