"""The decision route's fast path keeps the contract: the body, auth before validation, the session.

The route builds its JSON itself (no response-model validation) and runs the whole decision,
authorisation included, in ONE thread-pool call: the bytes must equal the pydantic model's, 401 /
403 / 404 must come before a 422 for ``at`` as with the other building routes (the route validates
``at`` itself, after authorising), and the request's database session must be given back on every path.
"""

from __future__ import annotations

import concurrent.futures
import math
import threading
from datetime import time as dt_time
from datetime import timedelta

import anyio.to_thread
import numpy as np
import pytest

import service.api.routes.decisions as routes
from service.api.routes.decisions import decision_json
from service.api.schemas.decisions import DecisionPublic, PlanStepPublic
from service.domain import decisions
from service.domain.decisions import ChampionCache, Controller, DecisionResult, PlanStep
from tests.conftest import T0, readings_series

AT = T0 + timedelta(days=1)


def _model_json(r: DecisionResult) -> bytes:
    return DecisionPublic(
        building_id=r.building_id, timestamp=r.timestamp, valid_until=r.valid_until,
        supply_airflow_m3s=r.supply_airflow_m3s, setpoint_c=r.setpoint_c, hvac_power_w=r.hvac_power_w,
        source=r.source, model_version=r.model_version, reason=r.reason,  # type: ignore[arg-type]
        plan=[PlanStepPublic(**s._asdict()) for s in r.plan],
    ).model_dump_json().encode()


@pytest.mark.parametrize("source", ["policy", "fallback"])
def test_decision_json_is_the_response_models_json(source) -> None:
    steps = [
        PlanStep(timestamp=AT + decisions.STEP * (k + 1), supply_airflow_m3s=np.float64(0.01 * k),
                 hvac_power_w=-1e-5 * k - 0.1, predicted_zone_temp_c=None if source == "fallback" else 24.0 + k / 3)
        for k in range(96 if source == "policy" else 1)
    ]
    r = DecisionResult(building_id="b-1", timestamp=AT.astimezone(decisions.dt.UTC), valid_until=AT + decisions.STEP,
                       supply_airflow_m3s=0.1234567890123, setpoint_c=24.0, hvac_power_w=-2170.5, source=source,
                       model_version=7 if source == "policy" else None, reason="why \"quoted\" \u00b0C", plan=steps)
    assert decision_json(r) == _model_json(r)


def test_a_non_finite_value_is_null_as_in_the_response_model() -> None:
    r = DecisionResult(building_id="b", timestamp=AT, valid_until=AT + decisions.STEP, supply_airflow_m3s=0.0,
                       setpoint_c=24.0, hvac_power_w=math.nan, source="fallback", model_version=None, reason="x",
                       plan=[PlanStep(timestamp=AT, supply_airflow_m3s=0.0, hvac_power_w=math.inf,
                                      predicted_zone_temp_c=None)])
    assert decision_json(r) == _model_json(r)
    assert b'"hvac_power_w":null' in decision_json(r)


def _decide(client, building_id, headers, at="2024-06-02T00:00:00Z"):
    return client.get(f"/v1/buildings/{building_id}/decision", params={"at": at}, headers=headers)


@pytest.mark.parametrize("at", ["not-a-time", "2024-06-02T00:07:00Z", "2024-06-02T00:00:00"])
def test_auth_is_answered_before_the_query_is_validated(client, make_building, admin_headers, at) -> None:
    a, b = make_building(), make_building()
    r = _decide(client, a.id, {}, at)
    assert r.status_code == 401 and r.json()["error"]["code"] == "unauthorized"
    assert r.headers["www-authenticate"] == 'Bearer realm="modnn"'
    r = _decide(client, a.id, {"Authorization": "Bearer mgw_not-a-real-token"}, at)
    assert r.status_code == 401 and r.json()["error"]["code"] == "invalid_token"
    assert r.headers["www-authenticate"] == 'Bearer realm="modnn", error="invalid_token"'
    for target in (a.id, "no-such-building"):  # the same 403 whether or not the building exists
        r = _decide(client, target, b.headers, at)
        assert r.status_code == 403 and r.headers["www-authenticate"].endswith('error="insufficient_scope"')
        assert r.json()["error"]["message"] == "this token does not grant access to this building"
    r = _decide(client, "no-such-building", admin_headers, at)
    assert r.status_code == 404 and r.json()["error"]["code"] == "not_found"
    r = _decide(client, a.id, a.headers, at)
    assert r.status_code == 422 and r.json()["error"]["code"] == "validation_error"
    assert r.json()["error"]["details"][0]["field"] == "at"


def test_admin_and_own_gateway_get_the_decision(client, make_building, admin_headers) -> None:
    b = make_building()
    for headers in (admin_headers, b.headers):
        r = _decide(client, b.id, headers)
        assert r.status_code == 200 and r.headers["content-type"] == "application/json"
        body = r.json()
        assert body["building_id"] == b.id and body["source"] == "fallback"
        assert body["reason"].startswith("no_readings")


def test_the_session_is_given_back_on_every_path(client, make_building, engine, app) -> None:
    pool = engine.pool
    if not hasattr(pool, "checkedout"):
        pytest.skip(f"{type(pool).__name__} does not count connections")
    b, other = make_building(), make_building()

    def boom(_inputs):
        raise RuntimeError("inference bug")

    app.state.champions = ChampionCache(
        lookup=lambda _s, _b: (1, 1),
        loader=lambda _id: Controller(version=1, history_steps=48, horizon_steps=96, plan=boom),
    )
    rows = readings_series(96, start=T0 + timedelta(minutes=15))
    assert client.post(b.url("/readings"), json={"readings": rows}, headers=b.headers).status_code == 200
    cases = [
        (b.headers, AT.isoformat(), 200),  # the policy path: inference_error fallback
        (b.headers, "2024-06-02T00:07:00Z", 422),  # refused by the route (off the grid)
        (b.headers, "garbage", 422),  # refused by the route's parse of ``at``, after authorising
        (other.headers, AT.isoformat(), 403),
        ({"Authorization": "Bearer nope"}, AT.isoformat(), 401),
    ]
    for headers, at, status in cases:
        r = _decide(client, b.id, headers, at)
        assert r.status_code == status, r.text
        assert app.state.recorder.flush()  # its thread's session, given back too
        assert pool.checkedout() == 0, (at, status)
    assert _decide(client, b.id, b.headers, AT.isoformat()).json()["reason"].startswith("inference_error")


def test_a_decision_costs_one_thread_pool_call(client, make_building, monkeypatch) -> None:
    b = make_building()
    _decide(client, b.id, b.headers)  # warm
    calls = []
    real = anyio.to_thread.run_sync

    async def counting(func, *args, **kwargs):
        calls.append(getattr(getattr(func, "func", func), "__name__", repr(func)))
        return await real(func, *args, **kwargs)

    monkeypatch.setattr(anyio.to_thread, "run_sync", counting)
    deciders = routes._deciders()

    class Counting(concurrent.futures.Executor):
        def submit(self, fn, /, *args, **kwargs):
            calls.append(getattr(getattr(fn, "func", fn), "__name__", repr(fn)))
            return deciders.submit(fn, *args, **kwargs)

    monkeypatch.setattr(routes, "_deciders", Counting)
    r = _decide(client, b.id, b.headers)
    assert r.status_code == 200
    # authorisation and the decision in one call on the decisions' own threads (the old route made six,
    # then two), none in anyio's pool; the record on its own thread
    assert calls == ["serve_decision"], calls


def test_the_record_is_written_behind_the_answer_and_read_after_it(client, make_building, app, monkeypatch) -> None:
    """The building's answer is complete before the decision's record is written (by the recorder's
    thread, within its delay), and GET /decisions right after it sees the record."""
    import threading

    b = make_building()
    rows = readings_series(96, start=T0 + timedelta(minutes=15))
    assert client.post(b.url("/readings"), json={"readings": rows}, headers=b.headers).status_code == 200
    events: list[str] = []
    answered = threading.Event()
    real = decisions.record_many

    def record_many(session, served):
        assert answered.wait(5)  # the record waits for nothing the answer needs
        events.append("record " + ",".join(d.source for d, _ in served))
        real(session, served)

    monkeypatch.setattr(decisions, "record_many", record_many)
    body = bytearray()

    async def receive():
        return {"type": "http.request", "body": b"", "more_body": False}

    async def send(message):
        if message["type"] == "http.response.start":
            events.append(f"status {message['status']}")
        elif message["type"] == "http.response.body":
            body.extend(message.get("body", b""))
            if not message.get("more_body", False):
                events.append("answered")
                answered.set()

    token = b.headers["Authorization"].encode()
    scope = {
        "type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "GET", "scheme": "http",
        "path": f"/v1/buildings/{b.id}/decision", "raw_path": f"/v1/buildings/{b.id}/decision".encode(),
        "query_string": f"at={AT.isoformat().replace('+', '%2B')}".encode(), "root_path": "",
        "headers": [(b"authorization", token), (b"host", b"test")], "client": ("127.0.0.1", 1), "server": ("test", 80),
    }
    # In a thread of its own: an earlier test (the browser tests' driver) may have left an event loop
    # running in this one.
    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        pool.submit(anyio.run, app, scope, receive, send).result(timeout=60)
    stored = client.get(b.url("/decisions"), headers=b.headers).json()["decisions"]  # flushes the recorder
    assert events == ["status 200", "answered", "record fallback"], events
    assert [row["source"] for row in stored] == ["fallback"] and b'"source":"fallback"' in bytes(body)


def test_records_are_written_in_batches_with_the_time_each_was_served(app, make_building) -> None:
    """Decisions queued within the recorder's delay go in one transaction; each keeps its served_at."""
    import dataclasses
    import time

    from service.domain.recorder import DecisionRecorder

    b = make_building()
    batches: list[int] = []
    real = decisions.record_many
    recorder = DecisionRecorder(app.state.sessionmaker, is_unavailable=lambda e: False, max_delay_s=0.2)
    base = decisions._fallback(building=_Building(b.id), at=AT, latest=None, setpoint_c=24.0, reason="r")
    try:
        decisions.record_many = lambda session, served: (batches.append(len(served)), real(session, served))[1]
        for k in range(5):
            recorder.submit(dataclasses.replace(base, timestamp=AT + k * decisions.STEP))
            time.sleep(0.01)
        assert recorder.flush()
        recorder.submit(dataclasses.replace(base, timestamp=AT, reason="again"))  # replaces the first
        recorder.close()
    finally:
        decisions.record_many = real
    assert batches == [5, 1]
    with app.state.sessionmaker() as s:
        stored = decisions.get_all(s, building_id=b.id)
    assert [d.ts for d in stored] == [AT + k * decisions.STEP for k in range(5)]
    assert stored[0].reason == "again" and stored[1].served_at < stored[0].served_at
    assert all(stored[k].served_at < stored[k + 1].served_at for k in range(1, 4))


def test_the_views_of_served_decisions_see_one_served_just_before(client, make_building, app, admin_headers) -> None:
    """GET /decisions and the dashboard's counts see a decision served just before them, although its
    record is written only when they ask (a recorder whose delay never runs out): the record must be
    in before their session's first read (a SQLite read transaction sees the database as of its
    first read; flushing after the authorisation query read nothing of it, found by CI)."""
    from service.domain.recorder import DecisionRecorder

    b = make_building()
    rows = readings_series(96, start=AT - timedelta(hours=24))
    assert client.post(b.url("/readings"), json={"readings": rows}, headers=b.headers).status_code == 200
    real = app.state.recorder
    app.state.recorder = DecisionRecorder(app.state.sessionmaker, is_unavailable=lambda e: False, max_delay_s=3600)
    try:
        def served(at=AT) -> str:
            r = _decide(client, b.id, b.headers, at=at.isoformat())
            assert r.status_code == 200
            return r.json()["source"]

        source = served()
        stored = client.get(b.url("/decisions"), headers=b.headers).json()["decisions"]
        assert [d["source"] for d in stored] == [source]

        source = served()  # the same interval again: the overview counts one decision per interval
        overview = client.get("/v1/dashboard/buildings", headers=admin_headers).json()["buildings"]
        counts = next(row["decisions_last_day"] for row in overview if row["id"] == b.id)
        assert counts == {"policy": int(source == "policy"), "fallback": int(source == "fallback")}

        served(AT + decisions.STEP)  # the next interval
        series = client.get(f"/v1/dashboard/buildings/{b.id}/series", headers=admin_headers, params={
            "start": (AT - timedelta(hours=1)).isoformat(), "end": (AT + timedelta(hours=1)).isoformat()}).json()
        assert sum(series["decisions"]["n"]) == 2
    finally:
        app.state.recorder.close()
        app.state.recorder = real


class _Building:
    """What _fallback reads of a building: its id and settings (the testbed's)."""

    def __init__(self, building_id: str) -> None:
        self.id = building_id
        self.hvac_supply_air_temp_c, self.hvac_airflow_min_m3s, self.hvac_airflow_max_m3s = 13.0, 0.0, 0.16
        self.comfort_occupied_lower_c, self.comfort_occupied_upper_c = 18.0, 24.0
        self.comfort_unoccupied_lower_c, self.comfort_unoccupied_upper_c = 18.0, 32.0
        self.peak_start, self.peak_end = dt_time(15, 0), dt_time(18, 0)


def test_a_failed_record_loses_only_the_record(client, make_building, app, monkeypatch, caplog) -> None:
    """A record that fails (any error, not only an unavailable database) is logged; the building got
    its answer and the next decision is served and stored."""
    b = make_building()
    rows = readings_series(96, start=T0 + timedelta(minutes=15))
    assert client.post(b.url("/readings"), json={"readings": rows}, headers=b.headers).status_code == 200
    real = decisions.record_many

    def broken(session, served):
        raise RuntimeError("record bug")

    monkeypatch.setattr(decisions, "record_many", broken)
    r = _decide(client, b.id, b.headers)
    assert r.status_code == 200 and r.json()["source"] == "fallback"
    assert app.state.recorder.flush()
    assert "served but not recorded" in caplog.text and "record bug" in caplog.text
    monkeypatch.setattr(decisions, "record_many", real)
    assert _decide(client, b.id, b.headers).status_code == 200
    assert len(client.get(b.url("/decisions"), headers=b.headers).json()["decisions"]) == 1


def test_the_fast_route_serves_and_answers_as_the_documented_route(client, make_building, admin_headers, app) -> None:
    """GET /decision is served by a plain Starlette route in front of the documented FastAPI route:
    every answer (auth, bearer parsing, a missing or bad ``at``, a decision) is the same from both."""
    from fastapi.routing import APIRoute
    from starlette.routing import Match

    scope = {"type": "http", "method": "GET", "path": "/v1/buildings/x/decision"}
    served = next(r for r in app.router.routes if r.matches(scope)[0] == Match.FULL)
    assert not isinstance(served, APIRoute) and served.name == "decision"
    doc = client.get("/openapi.json").json()["paths"]["/v1/buildings/{building_id}/decision"]["get"]
    assert {(p["name"], p["in"], p["required"]) for p in doc["parameters"]} == {
        ("building_id", "path", True), ("at", "query", True)
    }
    b = make_building()
    assert client.post(b.url("/readings"), json={"readings": readings_series(96, start=T0 + timedelta(minutes=15))},
                       headers=b.headers).status_code == 200
    cases = [
        ({}, {"at": AT.isoformat()}),
        ({"Authorization": "Basic " + b.token}, {"at": AT.isoformat()}),
        ({"Authorization": "Bearer"}, {"at": AT.isoformat()}),
        ({"Authorization": "Bearer "}, {"at": AT.isoformat()}),
        ({"Authorization": "bearer " + b.token}, {"at": AT.isoformat()}),
        ({"Authorization": "Bearer nope"}, {"at": AT.isoformat()}),
        (b.headers, {}),
        ({}, {}),
        (b.headers, {"at": "garbage"}),
        (b.headers, {"at": "2024-06-02T00:07:00Z"}),
        (b.headers, {"at": AT.isoformat()}),
        (admin_headers, {"at": AT.isoformat()}),
    ]

    def answers() -> list[tuple[int, object]]:
        got = [
            (r.status_code, r.json())
            for r in (client.get(b.url("/decision"), params=p, headers=h) for h, p in cases)
        ]
        for method in ("HEAD", "PUT"):  # GET (and POST, with a body) only, as the documented routes
            r = client.request(method, b.url("/decision"), params={"at": AT.isoformat()}, headers=b.headers)
            got.append((r.status_code, r.headers.get("allow")))
        return got

    fast = answers()
    metrics = client.get("/metrics").text
    assert 'modnn_http_requests_total{method="GET",route="/v1/buildings/{building_id}/decision",status="200"} 3' in metrics
    app.router.routes.remove(served)  # now the documented route answers
    documented = answers()
    assert fast == documented
    assert [status for status, _ in fast] == [401, 401, 401, 401, 200, 401, 422, 422, 422, 422, 200, 200, 405, 405]


def test_a_known_gateway_token_costs_no_statement_of_its_own(client, make_building, engine) -> None:
    """The building row of a token seen before comes from the process's cache; the decision's one read
    checks the token is still the building's (no authorisation statement)."""
    from sqlalchemy import event

    b = make_building()
    assert client.post(b.url("/readings"), json={"readings": readings_series(96, start=T0 + timedelta(minutes=15))},
                       headers=b.headers).status_code == 200
    assert _decide(client, b.id, b.headers, AT.isoformat()).status_code == 200  # authorised, cached
    statements: list[str] = []

    def listen(conn, cursor, statement, *args):
        if threading.current_thread().name != "modnn-champion-refresh":  # not the background champion lookup
            statements.append(statement)

    event.listen(engine, "before_cursor_execute", listen)
    try:
        assert _decide(client, b.id, b.headers, AT.isoformat()).status_code == 200
    finally:
        event.remove(engine, "before_cursor_execute", listen)
    selects = [st for st in statements if st.lstrip().upper().startswith("SELECT")]
    assert len(selects) == 1 and "gateway_token_hash" in selects[0] and "FROM readings" in selects[0], statements


def test_a_rotated_token_is_refused_on_its_next_decision(client, make_building, admin_headers) -> None:
    """Cached or not, a token rotated away answers 401 invalid_token (used for another building, 403),
    before a 422."""
    a, b = make_building(), make_building()
    rows = readings_series(96, start=T0 + timedelta(minutes=15))
    for x in (a, b):
        assert client.post(x.url("/readings"), json={"readings": rows}, headers=x.headers).status_code == 200
    old = a.headers
    assert _decide(client, a.id, old, AT.isoformat()).status_code == 200  # cached now
    assert _decide(client, b.id, old, AT.isoformat()).status_code == 403  # another building's path
    new_token = client.post(a.url("/gateway-token"), headers=admin_headers).json()["gateway_token"]
    r = _decide(client, a.id, old, "garbage")
    assert r.status_code == 401 and r.json()["error"]["code"] == "invalid_token"  # not the 422
    for _ in range(2):  # and it stays refused (the cache entry is gone, not re-added)
        r = _decide(client, a.id, old, AT.isoformat())
        assert r.status_code == 401 and r.json()["error"]["code"] == "invalid_token"
    new = {"Authorization": f"Bearer {new_token}"}
    assert _decide(client, a.id, new, AT.isoformat()).status_code == 200
    assert _decide(client, a.id, new, AT.isoformat()).status_code == 200  # from the cache
    assert _decide(client, a.id, admin_headers, AT.isoformat()).status_code == 200
