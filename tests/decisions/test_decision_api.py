"""The decision endpoint over HTTP: every fallback cause, bounds, the record of decisions.

The champion is injected here as a fake Controller (pure serving logic: timeouts,
invalid plans, bounds); the real champion trained by the registry is exercised in
tests/decisions/test_decision_champion.py.
"""

from __future__ import annotations

import threading
import time
from datetime import timedelta

import numpy as np
import pytest

from service.domain.decisions import ChampionCache, Controller
from tests.conftest import T0, readings_series

AT = T0 + timedelta(days=1)  # decisions after one day of readings


def _cache(plan=None, *, fail: Exception | None = None, version: int = 3, **controller) -> ChampionCache:
    def loader(_mv_id):
        if fail is not None:
            raise fail
        return Controller(version=version, plan=plan, **{"history_steps": 48, "horizon_steps": 96, **controller})

    return ChampionCache(lookup=lambda _s, _b: (42, version), loader=loader)


def _slow_champion(load_s: float) -> ChampionCache:
    """Champion v4 (model version 9) whose load takes ``load_s`` seconds."""

    def loader(_id):
        time.sleep(load_s)
        return Controller(version=4, history_steps=48, horizon_steps=96,
                          plan=lambda i: (np.full(96, -500.0), np.full(96, 24.0)))

    return ChampionCache(lookup=lambda _s, _b: (9, 4), loader=loader)


def _post_day(client, building, **overrides):
    rows = readings_series(96, start=T0 + timedelta(minutes=15), **overrides)  # ends exactly at AT
    r = client.post(building.url("/readings"), json={"readings": rows}, headers=building.headers)
    assert r.status_code == 200, r.text
    return rows


def _decide(client, building, at=AT):
    return client.get(building.url("/decision"), params={"at": at.isoformat()}, headers=building.headers)


def test_no_readings_falls_back(client, make_building, app) -> None:
    app.state.champions = _cache(lambda i: (np.zeros(96), np.zeros(96)))
    b = make_building()
    r = _decide(client, b)
    assert r.status_code == 200
    body = r.json()
    assert body["source"] == "fallback" and body["reason"].startswith("no_readings")
    assert body["supply_airflow_m3s"] == 0.0 and body["model_version"] is None


def test_no_champion_falls_back_with_on_off_rule(client, make_building, app) -> None:
    app.state.champions = ChampionCache(lookup=lambda _s, _b: None, loader=lambda _id: None)
    b = make_building()
    # zone at 26 C, occupied -> above 24 + 0.25: the rule switches cooling on at full airflow
    _post_day(client, b, zone_temp_c=26.0, occupancy=1.0, supply_airflow_m3s=0.0)
    body = _decide(client, b).json()
    assert body["source"] == "fallback" and body["reason"].startswith("no_champion")
    assert body["supply_airflow_m3s"] == pytest.approx(0.16)
    assert body["setpoint_c"] == 24.0
    assert body["hvac_power_w"] == pytest.approx(-1.2 * 1005 * 0.16 * (26.0 - 13.0))
    assert body["valid_until"] == (AT + timedelta(minutes=15)).isoformat().replace("+00:00", "Z")


def test_fallback_holds_state_inside_the_band_and_uses_unoccupied_setpoint(client, make_building, app) -> None:
    app.state.champions = ChampionCache(lookup=lambda _s, _b: None, loader=lambda _id: None)
    b = make_building()
    _post_day(client, b, zone_temp_c=24.1, occupancy=1.0, supply_airflow_m3s=0.16)  # inside band, was on
    assert _decide(client, b).json()["supply_airflow_m3s"] == pytest.approx(0.16)
    b2 = make_building(name="empty")
    _post_day(client, b2, zone_temp_c=30.0, occupancy=0.0, supply_airflow_m3s=0.0)  # unoccupied: 32 C
    body = _decide(client, b2).json()
    assert body["setpoint_c"] == 32.0 and body["supply_airflow_m3s"] == 0.0


def test_stale_reading_falls_back(client, make_building, app) -> None:
    app.state.champions = _cache(lambda i: (np.zeros(96), np.zeros(96)))
    b = make_building()
    _post_day(client, b)
    body = _decide(client, b, at=AT + timedelta(minutes=45)).json()  # last reading 45 min old > 30
    assert body["source"] == "fallback" and body["reason"].startswith("stale_reading")


def test_missing_latest_reading_inside_age_limit_falls_back(client, make_building, app) -> None:
    app.state.champions = _cache(lambda i: (np.zeros(96), np.zeros(96)))
    b = make_building()
    _post_day(client, b)
    body = _decide(client, b, at=AT + timedelta(minutes=15)).json()
    assert body["source"] == "fallback" and body["reason"].startswith("missing_inputs")


def test_gap_in_history_falls_back(client, make_building, app) -> None:
    app.state.champions = _cache(lambda i: (np.zeros(96), np.zeros(96)))
    b = make_building()
    rows = readings_series(96, start=T0 + timedelta(minutes=15))
    del rows[80]  # a hole inside the 48-step history window
    client.post(b.url("/readings"), json={"readings": rows}, headers=b.headers)
    body = _decide(client, b).json()
    assert body["source"] == "fallback" and body["reason"].startswith("missing_inputs")


@pytest.mark.parametrize(
    ("plan", "reason"),
    [
        (lambda i: (np.full(96, np.nan), np.full(96, 24.0)), "invalid_output"),
        (lambda i: (np.full(95, -100.0), np.full(95, 24.0)), "invalid_output"),
        (lambda i: (np.full(96, +500.0), np.full(96, 24.0)), "invalid_output"),  # heating from a cooling coil
        (lambda i: (np.full(96, -1e7), np.full(96, 24.0)), "invalid_output"),
        (lambda i: 1 / 0, "inference_error"),
        (lambda i: time.sleep(0.3) or (np.zeros(96), np.zeros(96)), "inference_timeout"),
    ],
)
def test_bad_policy_outputs_fall_back(client, make_building, app, settings, plan, reason) -> None:
    settings.decision_budget_ms = 100.0
    app.state.champions = _cache(plan)
    b = make_building()
    _post_day(client, b)
    body = _decide(client, b).json()
    assert body["source"] == "fallback"
    assert body["reason"].startswith(reason), body["reason"]
    assert 0.0 <= body["supply_airflow_m3s"] <= 0.16


def test_corrupt_champion_falls_back_and_is_not_reloaded_every_request(client, make_building, app) -> None:
    calls = []

    def loader(_id):
        calls.append(1)
        raise ValueError("checkpoint digest mismatch")

    app.state.champions = ChampionCache(lookup=lambda _s, _b: (7, 2), loader=loader)
    b = make_building()
    _post_day(client, b)
    for _ in range(3):
        body = _decide(client, b).json()
        assert body["source"] == "fallback" and body["reason"].startswith("model_unavailable")
    assert len(calls) == 1


def test_policy_decision_is_bounded_and_explained(client, make_building, app) -> None:
    seen = {}

    def plan(inputs):
        seen["inputs"] = inputs
        return np.full(96, -1000.0), np.linspace(24.0, 23.0, 96)

    app.state.champions = _cache(plan, version=5)
    b = make_building()
    _post_day(client, b, zone_temp_c=25.0, occupancy=1.0)
    body = _decide(client, b).json()
    assert body["source"] == "policy" and body["model_version"] == 5
    assert len(body["plan"]) == 96
    assert body["plan"][0]["predicted_zone_temp_c"] == pytest.approx(24.0)
    # 1 kW of cooling at 25 C zone, 13 C supply -> 1000 / (1.2 * 1005 * 12) m3/s
    assert body["supply_airflow_m3s"] == pytest.approx(1000 / (1.2 * 1005 * 12))
    assert all(0.0 <= s["supply_airflow_m3s"] <= 0.16 for s in body["plan"])
    inputs = seen["inputs"]
    assert len(inputs.history) == 48 and inputs.forecast_source == "persistence"
    assert inputs.price.max() == 3.0 and set(np.unique(inputs.comfort_upper_c)) <= {24.0, 32.0}


def test_policy_airflow_uses_the_champions_air_conversion(client, make_building, app) -> None:
    # A champion trained on a high-altitude building's readings (rho * cp ~990 J/(m3 K), not 1206): the same
    # planned kilowatt needs ~22 % more airflow there, and the reported power is what that airflow delivers.
    app.state.champions = _cache(lambda _i: (np.full(96, -1000.0), np.full(96, 24.0)), version=6,
                                 air_heat_capacity_j_m3k=990.0)
    b = make_building()
    _post_day(client, b, zone_temp_c=25.0, occupancy=1.0)
    body = _decide(client, b).json()
    assert body["source"] == "policy"
    assert body["supply_airflow_m3s"] == pytest.approx(1000 / (990.0 * 12))
    assert body["hvac_power_w"] == pytest.approx(-1000.0)


def test_forecasts_are_used_when_posted(client, make_building, app) -> None:
    seen = {}

    def plan(inputs):
        seen["temp"] = inputs.outdoor_temp_c
        return np.zeros(96), np.full(96, 24.0)

    app.state.champions = _cache(plan)
    b = make_building()
    _post_day(client, b)
    points = [
        {"timestamp": (AT + timedelta(minutes=15 * (k + 1))).isoformat(), "outdoor_temp_c": 30.0 + k / 10, "solar_w_m2": 0.0}
        for k in range(96)
    ]
    r = client.post(b.url("/forecasts"), json={"issued_at": AT.isoformat(), "points": points}, headers=b.headers)
    assert r.status_code in (200, 201), r.text
    _decide(client, b)
    assert seen["temp"][0] == pytest.approx(30.0) and seen["temp"][95] == pytest.approx(39.5)


def test_the_latest_forecast_issue_wins_and_a_partial_one_is_mixed(client, make_building, app) -> None:
    seen = {}

    def plan(inputs):
        seen["inputs"] = inputs
        return np.zeros(96), np.full(96, 24.0)

    app.state.champions = _cache(plan)
    b = make_building()
    _post_day(client, b, outdoor_temp_c=21.0)

    def post(issued_at, temp, steps):
        points = [
            {"timestamp": (AT + timedelta(minutes=15 * (k + 1))).isoformat(), "outdoor_temp_c": temp, "solar_w_m2": 1.0}
            for k in steps
        ]
        r = client.post(b.url("/forecasts"), json={"issued_at": issued_at.isoformat(), "points": points}, headers=b.headers)
        assert r.status_code in (200, 201), r.text

    post(AT - timedelta(hours=2), 30.0, range(10))
    post(AT - timedelta(hours=1), 35.0, range(5))  # later issue: wins for the first five steps only
    post(AT + timedelta(days=2), 40.0, range(96, 100))  # outside the horizon: ignored
    body = _decide(client, b).json()
    temp = seen["inputs"].outdoor_temp_c
    assert list(temp[:5]) == [35.0] * 5 and list(temp[5:10]) == [30.0] * 5
    assert (temp[10:] == 21.0).all()  # persistence: yesterday's reading
    assert seen["inputs"].forecast_source == "mixed"
    assert body["reason"].endswith("(weather: mixed)")


def test_a_horizon_longer_than_the_read_with_the_readings_still_gets_every_forecast(client, make_building, app) -> None:
    """The decision reads FORECAST_STEPS_READ forecast steps with its readings; a model with a longer
    horizon gets the rest from its own read, the same winners."""
    from service.domain.decisions import FORECAST_STEPS_READ

    seen = {}
    steps = FORECAST_STEPS_READ + 4

    def plan(inputs):
        seen["inputs"] = inputs
        return np.zeros(steps), np.full(steps, 24.0)

    app.state.champions = _cache(plan, horizon_steps=steps)
    b = make_building()
    _post_day(client, b, outdoor_temp_c=21.0)
    points = [{"timestamp": (AT + timedelta(minutes=15 * (k + 1))).isoformat(), "outdoor_temp_c": 30.0 + k / 10,
               "solar_w_m2": 1.0} for k in range(steps)]
    r = client.post(b.url("/forecasts"), json={"issued_at": AT.isoformat(), "points": points}, headers=b.headers)
    assert r.status_code in (200, 201), r.text
    body = _decide(client, b).json()
    assert body["source"] == "policy" and body["reason"].endswith("(weather: forecast)"), body["reason"]
    np.testing.assert_allclose(seen["inputs"].outdoor_temp_c, [30.0 + k / 10 for k in range(steps)])


def test_decisions_are_recorded_once_per_interval(client, make_building, app) -> None:
    app.state.champions = ChampionCache(lookup=lambda _s, _b: None, loader=lambda _id: None)
    b = make_building()
    _post_day(client, b)
    _decide(client, b)
    _decide(client, b)  # a retry replaces, not duplicates
    r = client.get(b.url("/decisions"), headers=b.headers)
    assert r.status_code == 200
    rows = r.json()["decisions"]
    assert len(rows) == 1 and rows[0]["source"] == "fallback"
    metrics = client.get("/metrics").text
    assert 'modnn_decisions_total{source="fallback"} 2' in metrics


@pytest.mark.parametrize("at", ["2024-06-02T00:07:00+00:00", "2024-06-02T00:00:00"])
def test_bad_at_is_422(client, make_building, at) -> None:
    b = make_building()
    r = client.get(b.url("/decision"), params={"at": at}, headers=b.headers)
    assert r.status_code == 422
    assert r.json()["error"]["code"] == "validation_error"


def test_other_buildings_token_is_403(client, make_building) -> None:
    a, b = make_building(name="a"), make_building(name="b")
    r = client.get(b.url("/decision"), params={"at": AT.isoformat()}, headers=a.headers)
    assert r.status_code == 403


def test_slow_champion_load_falls_back_then_serves_the_policy(client, make_building, app, settings) -> None:
    settings.decision_budget_ms = 100.0

    app.state.champions = _slow_champion(0.5)  # a torch import and artifact decode on a busy machine
    b = make_building()
    _post_day(client, b)
    started = time.monotonic()
    body = _decide(client, b).json()
    assert time.monotonic() - started < 0.45  # answered within the budget, not after the load
    assert body["source"] == "fallback" and body["reason"].startswith("model_loading")
    time.sleep(0.6)
    body = _decide(client, b).json()
    assert body["source"] == "policy" and body["model_version"] == 4


def test_a_budget_that_runs_out_during_the_champion_load_says_model_loading(
    client, make_building, app, settings, monkeypatch
) -> None:
    """The loop's budget can run out while the thread still waits for a loading champion (a thread
    that started late on a busy machine): the answer then says model_loading, not inference_timeout."""
    from service.domain import decisions as decisions_domain

    settings.decision_budget_ms = 100.0
    monkeypatch.setattr(decisions_domain, "_LOAD_WAIT_SHARE", 5.0)  # the thread would wait 500 ms

    app.state.champions = _slow_champion(0.6)
    b = make_building()
    _post_day(client, b)
    started = time.monotonic()
    body = _decide(client, b).json()
    assert time.monotonic() - started < 0.45  # the loop's answer at the budget
    assert body["source"] == "fallback" and body["reason"].startswith("model_loading"), body["reason"]
    time.sleep(0.8)  # the thread finishes its wait and records what was served
    stored = client.get(b.url("/decisions"), headers=b.headers).json()["decisions"]
    assert [d["reason"] for d in stored] == [body["reason"]]


def test_concurrent_requests_for_one_interval_store_one_decision(client, make_building, app) -> None:
    """Sixteen simultaneous requests for the same interval: all answered, one row stored (no 500)."""
    import concurrent.futures

    app.state.champions = ChampionCache(lookup=lambda _s, _b: None, loader=lambda _id: None)
    b = make_building()
    _post_day(client, b)
    with concurrent.futures.ThreadPoolExecutor(16) as pool:
        codes = list(pool.map(lambda _: _decide(client, b).status_code, range(48)))
    assert codes == [200] * 48
    rows = client.get(b.url("/decisions"), headers=b.headers).json()["decisions"]
    assert len(rows) == 1


def test_the_budget_answers_with_the_fallback_and_that_is_what_is_stored(client, make_building, app, settings) -> None:
    """The plan runs in the request's thread; past the budget the route serves the offered fallback at
    once, and the thread stores that fallback, not a late plan (it skips the plan if the budget ran out
    before it started; else the plan's result is dropped when it ends)."""
    settings.decision_budget_ms = 100.0
    plans = []

    def slow_plan(_inputs):
        plans.append("started")
        time.sleep(0.6)
        plans.append("ended")
        return np.full(96, -500.0), np.full(96, 24.0)

    app.state.champions = _cache(slow_plan)
    b = make_building()
    _post_day(client, b)
    for at in (AT, AT + timedelta(minutes=15)):
        if at != AT:
            client.post(b.url("/readings"), json={"readings": readings_series(1, start=at)}, headers=b.headers)
        started = time.monotonic()
        body = _decide(client, b, at=at).json()
        assert time.monotonic() - started < 0.5  # the budget's answer, not the plan's
        assert body["source"] == "fallback" and body["reason"].startswith("inference_timeout"), body["reason"]
    time.sleep(1.5)  # any plan still running ends and its thread records
    assert plans.count("started") == plans.count("ended")
    stored = client.get(b.url("/decisions"), headers=b.headers).json()["decisions"]
    assert len(stored) == 2
    for row in stored:
        assert row["source"] == "fallback" and row["reason"].startswith("inference_timeout")
        assert row["model_version"] is None


def test_race_serves_exactly_one_answer() -> None:
    from service.domain.decisions import DecisionRace

    policy, fallback = object(), object()
    race = DecisionRace()
    assert race.offer(fallback) is True  # type: ignore[arg-type]
    assert race.finish(policy) is policy  # type: ignore[arg-type]  # the thread was first
    assert race.expire() is None and not race.expired
    race = DecisionRace()
    race.offer(fallback)  # type: ignore[arg-type]
    assert race.expire() is fallback and race.expired  # the budget was first
    assert race.finish(policy) is fallback  # type: ignore[arg-type]  # the thread records what was served
    race = DecisionRace()
    assert race.expire() is None and race.expired  # the budget ran out before the offer: the loop waits
    assert race.offer(fallback) is False  # type: ignore[arg-type]  # so the thread answers with it, no plan
    assert race.finish(fallback) is fallback  # type: ignore[arg-type]
    race = DecisionRace()
    assert race.expire() is None
    assert race.finish(policy) is policy  # type: ignore[arg-type]  # an earlier fallback (stale reading...) stands
    loading, timeout = object(), object()
    race = DecisionRace()
    race.offer(timeout)  # type: ignore[arg-type]
    race.offer(loading)  # type: ignore[arg-type]  # a later offer says what the thread is doing now
    assert race.expire() is loading
    assert race.offer(timeout) is False  # type: ignore[arg-type]  # past the budget: the answer stays
    assert race.finish(policy) is loading  # type: ignore[arg-type]


def test_decisions_at_once_are_bounded_by_the_setting(client, make_building, app) -> None:
    """MODNN_DECISION_CONCURRENCY=1: two simultaneous requests plan one after the other, both answered."""
    import concurrent.futures
    import threading

    app.state.deciding = threading.BoundedSemaphore(1)
    active, peak, lock = [0], [0], threading.Lock()

    def plan(_inputs):
        with lock:
            active[0] += 1
            peak[0] = max(peak[0], active[0])
        time.sleep(0.15)
        with lock:
            active[0] -= 1
        return np.full(96, -500.0), np.full(96, 24.0)

    app.state.champions = _cache(plan)
    buildings = [make_building(name=f"b{i}") for i in range(2)]
    for b in buildings:
        _post_day(client, b)
        _decide(client, b)  # the champion loaded
    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        bodies = [f.result().json() for f in [pool.submit(_decide, client, b) for b in buildings]]
    assert [body["source"] for body in bodies] == ["policy", "policy"]
    assert peak[0] == 1
    app.state.deciding = threading.BoundedSemaphore(2)
    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        bodies = [f.result().json() for f in [pool.submit(_decide, client, b) for b in buildings]]
    assert peak[0] == 2  # the bound, not something else, kept them apart


def test_the_older_readings_are_read_only_when_needed(client, make_building, app, engine) -> None:
    """The decision reads the last HISTORY_READ of readings with the rest; yesterday's (for the
    persistence forecast) and a longer history in a second statement only when needed. Each case
    gets what the whole day of readings gives."""
    from sqlalchemy import event, select

    from service.control.forecast import persistence_weather
    from service.domain.decisions import HISTORY_READ, STEP
    from service.storage.models import Reading

    seen = {}

    def plan(inputs):
        seen["inputs"] = inputs
        return np.zeros(96), np.full(96, 24.0)

    b = make_building()
    _post_day(client, b)
    with app.state.sessionmaker() as s:
        stored = list(s.scalars(select(Reading).where(Reading.building_id == b.id).order_by(Reading.ts)))
    statements: list[str] = []

    def listen(_conn, _cursor, statement, *_args):
        if threading.current_thread().name == "modnn-champion-refresh":
            return  # the app's background champion lookup, not the decision's
        if statement.lstrip().upper().startswith("SELECT"):
            statements.append(statement)

    def decide(history_steps: int) -> int:
        """The decision's SELECTs (the champion is loaded already; the typical day is cached)."""
        app.state.champions = _cache(plan, history_steps=history_steps)
        assert _decide(client, b).json()["source"] == "policy"  # loads the champion, caches the rest
        statements.clear()
        event.listen(engine, "before_cursor_execute", listen)
        try:
            assert _decide(client, b).json()["source"] == "policy"
        finally:
            event.remove(engine, "before_cursor_execute", listen)
        return len(statements)

    # No forecast: persistence from yesterday's readings (older than HISTORY_READ for the later steps).
    assert decide(48) == 2
    expected_temp, expected_solar = persistence_weather(AT, stored, 96)
    assert np.array_equal(seen["inputs"].outdoor_temp_c, expected_temp)
    assert np.array_equal(seen["inputs"].solar_w_m2, expected_solar)
    assert len(set(expected_temp[HISTORY_READ // STEP :].tolist())) > 1  # the older readings mattered
    assert len(seen["inputs"].history) == 48
    points = [
        {"timestamp": (AT + timedelta(minutes=15 * (k + 1))).isoformat(), "outdoor_temp_c": 30.0, "solar_w_m2": 0.0}
        for k in range(96)
    ]

    def post(steps: range) -> None:
        body = {"issued_at": AT.isoformat(), "points": [points[k] for k in steps]}
        assert client.post(b.url("/forecasts"), json=body, headers=b.headers).status_code in (200, 201)

    # A forecast of steps 40-92: the steps before 40 take readings older than HISTORY_READ (read), the
    # last three the latest ones (read with the rest).
    post(range(40, 93))
    assert decide(48) == 2
    got = seen["inputs"].outdoor_temp_c
    assert seen["inputs"].forecast_source == "mixed"
    assert (got[40:93] == 30.0).all()
    assert np.array_equal(got[:40], expected_temp[:40]) and np.array_equal(got[93:], expected_temp[93:])
    # Steps 0-92 (an hourly issue, 45 minutes on): only the last three need yesterday's weather, and
    # the readings they take are within HISTORY_READ: one statement, the same values.
    post(range(0, 93))
    assert decide(48) == 1
    got = seen["inputs"].outdoor_temp_c
    assert (got[:93] == 30.0).all() and np.array_equal(got[93:], expected_temp[93:])
    assert np.array_equal(seen["inputs"].solar_w_m2[93:], expected_solar[93:])
    assert len(set(expected_temp[93:].tolist())) > 1  # not all the latest reading's
    # A whole forecast: one statement, the same history.
    post(range(96))
    assert decide(48) == 1
    assert (seen["inputs"].outdoor_temp_c == 30.0).all() and seen["inputs"].forecast_source == "forecast"
    history_48 = seen["inputs"].history
    # A longer history than HISTORY_READ: read too, and its last 48 rows are the same.
    assert decide(60) == 2
    history_60 = seen["inputs"].history
    assert len(history_60) == 60
    assert np.array_equal(history_60.zone_temp_c[-48:], history_48.zone_temp_c)
    assert history_60.timestamps_utc.astype(np.int64).tolist() == [int(r.ts.timestamp()) for r in stored[-60:]]
