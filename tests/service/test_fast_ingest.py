"""The ingestion POSTs' fast path (service/api/fastpath.py) answers as the documented routes do.

Two apps on one database: one as served (the fast routes in front), one with the fast routes taken
out (only the documented FastAPI routes). Every request of a catalogue (valid batches, the bad-input
catalogue, tokens, content types, size limits, the data trigger) goes to both, each on its own
building with the same history: the same status, body and challenge. Then what the cache of gateway
tokens must not change: a rotated token is refused on its next POST, by any app instance, and writes
nothing; and the data trigger across two app instances (two processes) sharing the database.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from datetime import timedelta
from typing import Any

import pytest
from sqlalchemy import Engine, select, update

from service.api.app import create_app
from service.api.fastpath import FastPostRoute
from service.domain.security import hash_token
from service.storage.models import ForecastLatest, ForecastPoint, Reading, TrainingRun
from tests.conftest import ADMIN_TOKEN, T0, TestClient, reading, readings_series
from tests.reliability.test_bad_inputs import BODIES

ADMIN = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
JSON = {"Content-Type": "application/json"}


def _documented_only(app: Any) -> Any:
    app.router.routes[:] = [r for r in app.router.routes if not isinstance(r, FastPostRoute)]
    return app


@pytest.fixture
def twin(settings_factory: Callable[..., Any], engine: Engine) -> Iterator[Callable[..., tuple[TestClient, TestClient]]]:
    """``twin(**settings)`` -> (client of the app as served, client of the documented routes only)."""
    opened: list[TestClient] = []

    def make(**overrides: Any) -> tuple[TestClient, TestClient]:
        settings = settings_factory(**overrides)
        fast = TestClient(create_app(settings, engine=engine))
        slow = TestClient(_documented_only(create_app(settings, engine=engine)))
        for c in (fast, slow):
            c.__enter__()
            opened.append(c)
        assert any(isinstance(r, FastPostRoute) for r in fast.app.router.routes)
        return fast, slow

    yield make
    for c in opened:
        c.__exit__(None, None, None)


def _building(client: TestClient, name: str) -> tuple[str, str]:
    response = client.post("/v1/buildings", json={"name": name, "timezone": "Etc/GMT+7"}, headers=ADMIN)
    assert response.status_code == 201, response.text
    return response.json()["id"], response.json()["gateway_token"]


def _answer(response: Any, run_ids: dict[str, str]) -> tuple[Any, ...]:
    body: Any = response.content
    if response.headers.get("content-type") == "application/json":
        body = response.json()
        run = body.get("training_run") if isinstance(body, dict) else None
        if run:  # the two buildings' runs have their own ids: the first seen is "run 1", ...
            run["id"] = run_ids.setdefault(run["id"], f"run {len(run_ids) + 1}")
    return (response.status_code, body, response.headers.get("content-type"),
            response.headers.get("www-authenticate"), response.headers.get("retry-after"))


def _forecast(hours: float, *, outdoor: float = 30.0, points: int = 96, **point: Any) -> bytes:
    issued = T0 + timedelta(hours=hours)
    return json.dumps({"issued_at": issued.isoformat(), "points": [
        {"timestamp": (issued + timedelta(minutes=15 * (k + 1))).isoformat(), "outdoor_temp_c": outdoor + k / 10,
         "solar_w_m2": float(k), **point} for k in range(points)]}).encode()


def _readings(rows: list[dict[str, Any]]) -> bytes:
    return json.dumps({"readings": rows}).encode()


# (what, path suffix, body, headers: "own" | "none" | "other" | "admin" | "basic" | "wrong", content type or None)
CATALOGUE: list[tuple[str, str, bytes, str, str | None]] = [
    ("new readings", "/readings", _readings(readings_series(3)), "own", "application/json"),
    ("the same again", "/readings", _readings(readings_series(3)), "own", "application/json"),
    ("one changed, one new", "/readings", _readings([reading(T0, zone_temp_c=30.0), reading(T0 + timedelta(hours=1))]), "own", "application/json"),
    ("an empty batch", "/readings", b'{"readings": []}', "own", "application/json"),
    ("charset parameter", "/readings", _readings(readings_series(2, start=T0 + timedelta(hours=2))), "own", "application/json; charset=utf-8"),
    ("sparse batch", "/readings", _readings([reading(T0 + timedelta(days=9)), reading(T0 + timedelta(days=2))]), "own", "application/json"),
    *[(f"bad body: {name}", "/readings", body, "own", "application/json") for name, body, *_ in BODIES],
    ("no token", "/readings", _readings(readings_series(1)), "none", "application/json"),
    ("a wrong token", "/readings", _readings(readings_series(1)), "wrong", "application/json"),
    ("another building's token", "/readings", _readings(readings_series(1)), "other", "application/json"),
    ("another building's token, bad body", "/readings", b'{"readings": "garbage"}', "other", "application/json"),
    ("another building's token, malformed JSON", "/readings", b'{"readings": [', "other", "application/json"),
    ("the admin", "/readings", _readings(readings_series(1, start=T0 + timedelta(hours=5))), "admin", "application/json"),
    ("Basic, not Bearer", "/readings", _readings(readings_series(1)), "basic", "application/json"),
    ("text/plain", "/readings", _readings(readings_series(1)), "own", "text/plain"),
    ("no content type", "/readings", _readings(readings_series(1)), "own", None),
    ("+json content type", "/readings", _readings(readings_series(1, start=T0 + timedelta(hours=6))), "own", "application/vnd.modnn+json"),
    ("more rows than the limit", "/readings", _readings(readings_series(6)), "own", "application/json"),
    ("more rows than the limit, one bad", "/readings", _readings([*readings_series(5), reading(T0, occupancy=7.0)]), "own", "application/json"),
    ("at the limit, braces in a string", "/readings", _readings([reading(T0 + timedelta(hours=8), timestamp="{{{{{{")]), "own", "application/json"),
    # The fast path parses the timestamp with pydantic's own checks (schemas.readings.FastTimestamp):
    # what it accepts is what the documented schema accepts, with the same values.
    *[(f"timestamp {ts!r}", "/readings", _readings([reading(T0, timestamp=ts)]), "own", "application/json") for ts in (
        1717200000, "1717201800", "1900-01-01T00:00:00Z", "1900-01-01T00:00:00+01:00", "1899-12-31T23:00:00-01:00",
        "8999-12-31T23:45:00Z", "9000-01-01T00:00:00Z", "8999-12-31T23:30:00-01:00", "9000-01-01T00:30:00+01:00",
        "2024-06-01", "2024-06-01 00:15:00+00:00", "2024-06-01T00:30Z", True, None)],
    ("a new issue", "/forecasts", _forecast(1, points=5), "own", "application/json"),
    ("the same issue again", "/forecasts", _forecast(1, points=5), "own", "application/json"),
    ("the issue corrected", "/forecasts", _forecast(1, outdoor=31.0, points=5), "own", "application/json"),
    ("an older issue posted late", "/forecasts", _forecast(0.5, outdoor=20.0, points=5), "own", "application/json"),
    ("a bad point", "/forecasts", _forecast(2, points=3, solar_w_m2=-1.0), "own", "application/json"),
    ("an unknown point field", "/forecasts", _forecast(2, points=3, wind=1.0), "own", "application/json"),
    ("an off-grid point", "/forecasts", _forecast(2.1, points=2), "own", "application/json"),
    ("a naive issued_at", "/forecasts", b'{"issued_at": "2024-06-01T00:00:00", "points": []}', "own", "application/json"),
    ("too many points", "/forecasts", _forecast(3, points=6), "own", "application/json"),
    ("forecast, no token", "/forecasts", _forecast(3, points=2), "none", "application/json"),
    ("forecast, another building's token", "/forecasts", _forecast(3, points=2), "other", "application/json"),
    ("forecast, malformed", "/forecasts", b'{"issued_at": ', "own", "application/json"),
]


def test_the_fast_routes_answer_as_the_documented_ones(twin, engine: Engine) -> None:
    fast, slow = twin(max_batch_rows=5, first_training_days=1)
    other_id, other_token = _building(fast, "other")
    served = {"fast": _building(fast, "a"), "slow": _building(slow, "b")}
    run_ids: dict[str, dict[str, str]] = {"fast": {}, "slow": {}}
    for what, suffix, body, who, content_type in CATALOGUE:
        answers = []
        for name, client in (("fast", fast), ("slow", slow)):
            building_id, token = served[name]
            headers = {"none": {}, "own": {"Authorization": f"Bearer {token}"}, "other": {"Authorization": f"Bearer {other_token}"},
                       "admin": ADMIN, "basic": {"Authorization": f"Basic {token}"},
                       "wrong": {"Authorization": "Bearer mgw_not-a-token"}}[who]
            if content_type is not None:
                headers = {**headers, "Content-Type": content_type}
            response = client.post(f"/v1/buildings/{building_id}{suffix}", content=body, headers=headers)
            answers.append(_answer(response, run_ids[name]))
        assert answers[0] == answers[1], what
    # The data trigger answered the same too (first_training_days=1: the sparse batch completed the span).
    assert answers[0][1] == answers[1][1]
    last = _answer(fast.post(f"/v1/buildings/{served['fast'][0]}/readings", content=b'{"readings": []}',
                             headers={"Authorization": f"Bearer {served['fast'][1]}", **JSON}), run_ids["fast"])
    assert last[1]["training_run"] == {"id": "run 1", "status": "queued"}
    # And both buildings hold the same data (the values and keys; not the times of the requests).
    tables = [
        (Reading.ts, Reading.zone_temp_c, Reading.outdoor_temp_c, Reading.solar_w_m2, Reading.occupancy,
         Reading.hvac_power_w, Reading.supply_airflow_m3s),
        (ForecastPoint.ts, ForecastPoint.issued_at, ForecastPoint.outdoor_temp_c, ForecastPoint.solar_w_m2),
        (ForecastLatest.ts, ForecastLatest.issued_at, ForecastLatest.outdoor_temp_c, ForecastLatest.solar_w_m2),
    ]
    with engine.connect() as conn:
        stored = {
            name: [conn.execute(select(*cols).where(cols[0].class_.building_id == served[name][0]).order_by(*cols[:2])).all()
                   for cols in tables]
            for name in ("fast", "slow")
        }
    assert stored["fast"] == stored["slow"]
    assert [len(rows) for rows in stored["fast"]] == [11, 10, 7]  # 11: one timestamp case is on the grid and new


def test_the_fast_path_serves_the_gateways_posts(twin) -> None:
    fast, _ = twin()
    building_id, token = _building(fast, "a")
    served: list[str] = []
    route = next(r for r in fast.app.router.routes if isinstance(r, FastPostRoute) and r.path.endswith("/readings"))
    serve = route.serve

    def spy(state, token_, building, body):  # type: ignore[no-untyped-def]
        out = serve(state, token_, building, body)
        served.append("fast" if out is not None else "handed over")
        return out

    route.serve = spy
    try:
        headers = {"Authorization": f"Bearer {token}", **JSON}
        assert fast.post(f"/v1/buildings/{building_id}/readings", content=_readings(readings_series(1)), headers=headers).status_code == 200
        assert fast.post(f"/v1/buildings/{building_id}/readings", content=b'{"readings": 1}', headers=headers).status_code == 422
    finally:
        route.serve = serve
    assert served == ["fast", "handed over"]
    # The request metrics name the route by its template either way.
    text = fast.get("/metrics").text
    assert 'route="/v1/buildings/{building_id}/readings",status="200"' in text
    assert 'route="/v1/buildings/{building_id}/readings",status="422"' in text


@pytest.mark.parametrize("suffix", ["/readings", "/forecasts"])
def test_a_rotated_token_is_refused_on_its_next_post(twin, engine: Engine, suffix: str) -> None:
    fast, _ = twin()
    other, _ = twin()  # another process on the same database: the rotation happens there
    building_id, old = _building(fast, "a")
    url = f"/v1/buildings/{building_id}{suffix}"
    first = _readings(readings_series(2)) if suffix == "/readings" else _forecast(1, points=4)
    assert fast.post(url, content=first, headers={"Authorization": f"Bearer {old}", **JSON}).status_code == 200
    assert fast.app.state.gateways.get(hash_token(old)) is not None  # the cache holds the token now
    rotated = other.post(f"/v1/buildings/{building_id}/gateway-token", headers=ADMIN)
    assert rotated.status_code == 200, rotated.text
    new = rotated.json()["gateway_token"]
    with engine.connect() as conn:
        before = [conn.execute(select(t)).all() for t in (Reading.__table__, ForecastPoint.__table__)]
    later = _readings(readings_series(2, start=T0 + timedelta(days=1))) if suffix == "/readings" else _forecast(2, points=4)
    off_grid = (_readings([reading(T0 + timedelta(minutes=7))]) if suffix == "/readings" else _forecast(2.1, points=2))
    for body in (later, off_grid):  # a valid body, and one the domain refuses (422): 401 first
        response = fast.post(url, content=body, headers={"Authorization": f"Bearer {old}", **JSON})
        assert response.status_code == 401
        assert response.json() == {"error": {"code": "invalid_token", "message": "unknown or revoked token", "details": []}}
        assert response.headers["www-authenticate"] == 'Bearer realm="modnn", error="invalid_token"'
        assert fast.app.state.gateways.get(hash_token(old)) is None
    with engine.connect() as conn:
        assert [conn.execute(select(t)).all() for t in (Reading.__table__, ForecastPoint.__table__)] == before
    assert fast.post(url, content=later, headers={"Authorization": f"Bearer {new}", **JSON}).status_code == 200
    # A cached token whose cache entry names another building is authorised afresh: 403 as always.
    b_id, _ = _building(fast, "b")
    response = fast.post(f"/v1/buildings/{b_id}{suffix}", content=later, headers={"Authorization": f"Bearer {new}", **JSON})
    assert response.status_code == 403 and response.json()["error"]["code"] == "forbidden"


def test_the_data_trigger_across_two_app_instances(twin, engine: Engine) -> None:
    """Two processes (the API replicas, or the API and the scheduler's worker) on one database: each
    answer's ``training_run`` is what the database says after that batch, whichever process queued or
    finished the run."""
    one, _ = twin(first_training_days=1, retrain_every_days=1)
    two, _ = twin(first_training_days=1, retrain_every_days=1)
    building_id, token = _building(one, "a")
    headers = {"Authorization": f"Bearer {token}", **JSON}
    rows = [reading(T0 + timedelta(minutes=15 * (k + 1))) for k in range(2 * 96 + 2)]

    def post(client: TestClient, chunk: list[dict[str, Any]]) -> Any:
        response = client.post(f"/v1/buildings/{building_id}/readings", content=_readings(chunk), headers=headers)
        assert response.status_code == 200, response.text
        return response.json()["training_run"]

    assert post(one, rows[:95]) is None
    run = post(two, rows[95:96])  # the reading that completes the first day, through the other instance
    assert run is not None and run["status"] == "queued"
    assert post(one, rows[96:97]) == run  # this instance reports the other's run while it is active
    with engine.begin() as conn:  # a worker elsewhere claims it ...
        conn.execute(update(TrainingRun).where(TrainingRun.id == run["id"]).values(status="running"))
    assert post(two, rows[97:98]) == {"id": run["id"], "status": "running"}
    with engine.begin() as conn:  # ... and finishes it
        conn.execute(update(TrainingRun).where(TrainingRun.id == run["id"]).values(status="succeeded"))
    assert post(one, rows[98 : 2 * 96 - 1]) is None  # the next day is not complete yet
    again = post(one, rows[2 * 96 - 1 : 2 * 96])
    assert again is not None and again["id"] != run["id"] and again["status"] == "queued"
    with engine.connect() as conn:
        data_end = conn.execute(select(TrainingRun.data_end).where(TrainingRun.id == again["id"])).scalar_one()
    assert data_end == T0 + timedelta(days=2)  # the completing reading, exactly one day after the first run's
    assert post(two, rows[2 * 96 :]) == again
    # A failed run counts as a run: its data_end, not the first reading, starts the next span.
    with engine.begin() as conn:
        conn.execute(update(TrainingRun).where(TrainingRun.id == again["id"]).values(status="failed"))
    assert post(two, [reading(T0 + timedelta(days=2, hours=3))]) is None


@pytest.mark.parametrize("seed", [5, 6])
def test_forecast_counts_are_what_was_stored_before(session, seed: int) -> None:
    """The forecast ingestion finds an issue's stored points through the winners (forecasts._stored_points):
    the counts of every post (issues out of order, late, re-posted with subsets and changes) are those
    of a plain model of what is stored."""
    import random

    from service.domain import buildings, forecasts
    from tests.service.test_forecast_latest import P

    rng = random.Random(seed)
    building, _ = buildings.create(session, name="counts", timezone="UTC")
    stored: dict[tuple[Any, Any], tuple[float, float]] = {}  # (issued_at, ts) -> values
    issues: list[Any] = []
    step = timedelta(minutes=15)
    for _op in range(60):
        if issues and rng.random() < 0.4:
            issued = rng.choice(issues)
        else:
            issued = T0 + timedelta(hours=rng.randrange(0, 48))
            issues.append(issued)
        first = rng.randrange(0, 150)
        points = [P(T0 + (first + k) * step, float(rng.choice([10, 20, 30])), float(rng.choice([0, 100])))
                  for k in range(rng.randrange(1, 60))]
        expected = {"inserted": 0, "updated": 0, "unchanged": 0}
        for p in points:
            old = stored.get((issued, p.timestamp))
            kind = "inserted" if old is None else "unchanged" if old == (p.outdoor_temp_c, p.solar_w_m2) else "updated"
            expected[kind] += 1
            stored[(issued, p.timestamp)] = (p.outdoor_temp_c, p.solar_w_m2)
        result = forecasts.ingest(session, building_id=building.id, issued_at=issued, points=points)
        assert {"inserted": result.inserted, "updated": result.updated, "unchanged": result.unchanged} == expected
    rows = session.execute(select(ForecastPoint.issued_at, ForecastPoint.ts, ForecastPoint.outdoor_temp_c,
                                  ForecastPoint.solar_w_m2).where(ForecastPoint.building_id == building.id)).all()
    assert {(i, t): (o, s) for i, t, o, s in rows} == stored


def test_other_methods_are_answered_as_before(twin) -> None:
    fast, slow = twin()
    for method in ("PUT", "DELETE", "PATCH", "HEAD", "OPTIONS"):
        for suffix in ("/readings", "/forecasts"):
            answers = [c.request(method, f"/v1/buildings/x{suffix}") for c in (fast, slow)]
            assert [(r.status_code, r.headers.get("allow"), r.content) for r in answers][0] == (
                answers[1].status_code, answers[1].headers.get("allow"), answers[1].content), (method, suffix)
            assert answers[0].status_code == 405
