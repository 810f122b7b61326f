"""``POST .../decision``: the interval's readings and its decision in one request.

Its answer is what ``POST .../readings`` and then ``GET .../decision?at=`` answer on the same data (the
decision's body plus the readings' counts and ``training_run``); a refused request writes nothing and
decides nothing; the fast path (a gateway's token and JSON body, served in one call of the decisions'
executor) and the documented FastAPI route give the same answers.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from datetime import timedelta
from typing import Any

import numpy as np
import pytest
from sqlalchemy import Engine, func, select
from sqlalchemy.exc import OperationalError

import service.api.routes.decisions as routes
from service.api.errors import unavailable_message
from service.domain.decisions import ChampionCache, Controller
from service.storage.models import Decision, Reading
from tests.conftest import ADMIN_TOKEN, T0, TestClient, reading, readings_series
from tests.reliability.test_bad_inputs import BODIES
from tests.service.test_fast_ingest import _building, twin

ADMIN = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
JSON = {"Content-Type": "application/json"}
AT = T0 + timedelta(days=1)  # the first day's readings end here
PATH = "/v1/buildings/{building_id}/decision"


def _champion() -> ChampionCache:
    """A fake champion whose plan depends on the readings (the decision sees the request's reading)."""

    def plan(inputs: Any) -> tuple[np.ndarray, np.ndarray]:
        last = float(np.asarray(inputs.zone_temp_c)[-1]) if hasattr(inputs, "zone_temp_c") else 0.0
        return np.full(96, -1000.0 - 10.0 * last), np.full(96, 24.0)

    def loader(_mv_id: Any) -> Controller:
        return Controller(version=3, plan=plan, history_steps=48, horizon_steps=96)

    return ChampionCache(lookup=lambda _s, _b: (42, 3), loader=loader)


__all__ = ["twin"]  # test_fast_ingest's fixture: (the app as served, the documented routes only)


@pytest.fixture
def apps(request: pytest.FixtureRequest, engine: Engine) -> Callable[..., tuple[TestClient, TestClient]]:
    """``apps(**settings)`` -> (the app as served, the app with the documented routes only), both on
    ``engine``'s database, both with the fake champion."""
    pair = request.getfixturevalue("twin")

    def make(**overrides: Any) -> tuple[TestClient, TestClient]:
        fast, slow = pair(**overrides)
        assert routes.fast_post_decision_route in fast.app.router.routes
        assert routes.fast_post_decision_route not in slow.app.router.routes
        for c in (fast, slow):
            c.app.state.champions = _champion()
        return fast, slow

    return make


def _body(at: Any, rows: list[dict[str, Any]] | None = None) -> bytes:
    return json.dumps({"at": at.isoformat() if hasattr(at, "isoformat") else at,
                       **({} if rows is None else {"readings": rows})}).encode()


def _answer(response: Any, building_id: str, run_ids: dict[str, str]) -> tuple[Any, ...]:
    """The response with the building's id and its training runs' ids made comparable across buildings."""
    body: Any = response.content
    if response.headers.get("content-type") == "application/json":
        body = json.loads(response.content.replace(building_id.encode(), b"<building>"))
        run = body.get("training_run") if isinstance(body, dict) else None
        if run:
            run["id"] = run_ids.setdefault(run["id"], f"run {len(run_ids) + 1}")
    return (response.status_code, body, response.headers.get("content-type"),
            response.headers.get("www-authenticate"), response.headers.get("retry-after"))


def _stored(engine: Engine, building_id: str) -> tuple[list[Any], list[Any]]:
    """The building's readings and recorded decisions (the values, not the times of the requests)."""
    with engine.connect() as conn:
        rows = conn.execute(select(Reading.ts, Reading.zone_temp_c, Reading.occupancy)
                            .where(Reading.building_id == building_id).order_by(Reading.ts)).all()
        decided = conn.execute(select(Decision.ts, Decision.source, Decision.supply_airflow_m3s, Decision.reason)
                               .where(Decision.building_id == building_id).order_by(Decision.ts)).all()
    return rows, decided


def _flush(client: TestClient) -> None:
    client.app.state.recorder.flush()


def test_the_answer_is_the_readings_post_then_the_decision_get(apps, engine: Engine) -> None:
    """Building A asks ``POST /decision``, building B (same data) ``POST /readings`` then ``GET /decision``:
    every answer is B's decision plus B's readings answer, and both hold the same readings and records;
    the first day completes the span, so the training run the readings queued is reported too."""
    client, _ = apps(first_training_days=1)
    a, a_token = _building(client, "a")
    b, b_token = _building(client, "b")
    ha, hb = {"Authorization": f"Bearer {a_token}", **JSON}, {"Authorization": f"Bearer {b_token}", **JSON}
    runs_a: dict[str, str] = {}
    runs_b: dict[str, str] = {}
    history = readings_series(95, start=T0 + timedelta(minutes=15))
    steps: list[tuple[Any, list[dict[str, Any]] | None]] = [
        (AT - timedelta(minutes=15), history),  # a backlog: 95 readings, no span complete yet
        (AT, [reading(AT)]),  # completes the first day: a run is queued
        (AT, [reading(AT)]),  # the same body again: unchanged, the same decision
        (AT, [reading(AT, zone_temp_c=30.0)]),  # a corrected reading: updated, another plan
        (AT + timedelta(minutes=15), [reading(AT + timedelta(minutes=15))]),
        (AT + timedelta(minutes=30), []),  # no readings: the GET's decision (a stale-reading fallback or not)
        (AT + timedelta(minutes=30), None),  # readings omitted: the same
        (AT + timedelta(hours=3), [reading(AT + timedelta(hours=3)), reading(AT + timedelta(hours=2))]),
    ]
    sources = set()
    for at, rows in steps:
        one = client.post(f"/v1/buildings/{a}/decision", content=_body(at, rows), headers=ha)
        assert one.status_code == 200, one.text
        ingested = client.post(f"/v1/buildings/{b}/readings", content=json.dumps({"readings": rows or []}), headers=hb)
        decided = client.get(f"/v1/buildings/{b}/decision", params={"at": at.isoformat()}, headers=hb)
        assert ingested.status_code == 200 and decided.status_code == 200
        expected = _answer(decided, b, runs_b)[1]
        counts = _answer(ingested, b, runs_b)[1]
        expected["readings"] = {k: counts[k] for k in ("inserted", "updated", "unchanged")}
        expected["training_run"] = counts["training_run"]
        got = _answer(one, a, runs_a)
        assert got[1] == expected, at
        assert list(got[1]) == list(expected)  # the decision's fields, then readings and training_run
        assert got[2] == "application/json"
        sources.add(got[1]["source"])
    assert sources == {"policy", "fallback"}
    assert runs_a == {next(iter(runs_a)): "run 1"}  # the run the completing reading queued, reported
    assert got[1]["training_run"] == {"id": "run 1", "status": "queued"}
    _flush(client)
    assert _stored(engine, a) == _stored(engine, b)
    assert len(_stored(engine, a)[1]) == 5  # one record per interval decided
    text = client.get("/metrics").text
    assert 'route="/v1/buildings/{building_id}/decision",status="200"' in text


def _catalogue(other: str) -> list[tuple[str, bytes, str, str | None]]:
    """(what, body, who: own | none | wrong | other | admin | basic, content type) of POST /decision."""
    good = _body(AT, [reading(AT)])
    bad_bodies = [(f"bad reading: {name}", body.replace(b'{"readings"', b'{"at": "' + AT.isoformat().encode() + b'", "readings"', 1))
                  for name, body, *_ in BODIES]
    return [
        ("a day, then the decision", _body(AT, readings_series(96, start=T0 + timedelta(minutes=15))), "own", "application/json"),
        ("the same again", _body(AT, readings_series(96, start=T0 + timedelta(minutes=15))), "own", "application/json"),
        ("one reading", _body(AT + timedelta(minutes=15), [reading(AT + timedelta(minutes=15))]), "own", "application/json"),
        ("no readings", _body(AT + timedelta(minutes=15), []), "own", "application/json"),
        ("readings omitted", _body(AT + timedelta(minutes=15)), "own", "application/json"),
        ("charset parameter", good, "own", "application/json; charset=utf-8"),
        *[(what, body, "own", "application/json") for what, body in bad_bodies],
        ("an off-grid reading", _body(AT, [reading(AT + timedelta(minutes=7))]), "own", "application/json"),
        ("a reading too far ahead", _body(AT, [reading(T0 + timedelta(days=365 * 80))]), "own", "application/json"),
        ("an off-grid at", _body("2024-06-02T00:07:00+00:00", [reading(AT)]), "own", "application/json"),
        ("a naive at", _body("2024-06-02T00:00:00", [reading(AT)]), "own", "application/json"),
        ("at is not a time", _body("soon", [reading(AT)]), "own", "application/json"),
        ("at missing", json.dumps({"readings": [reading(AT)]}).encode(), "own", "application/json"),
        ("an unknown field", b'{"at": "' + AT.isoformat().encode() + b'", "extra": 1}', "own", "application/json"),
        ("malformed JSON", b'{"at": ', "own", "application/json"),
        ("not an object", b"[]", "own", "application/json"),
        ("more rows than the limit", _body(AT, readings_series(200, start=T0 + timedelta(days=2))), "own", "application/json"),
        ("no token", good, "none", "application/json"),
        ("a wrong token", good, "wrong", "application/json"),
        ("another building's token", good, "other", "application/json"),
        ("another building's token, bad reading", _body(AT, [reading(AT, occupancy=5.0)]), "other", "application/json"),
        ("the admin", _body(AT + timedelta(minutes=30), [reading(AT + timedelta(minutes=30))]), "admin", "application/json"),
        ("the admin, a building that does not exist", good, "admin-404", "application/json"),
        ("Basic, not Bearer", good, "basic", "application/json"),
        ("text/plain", good, "own", "text/plain"),
        ("no content type", good, "own", None),
        ("+json content type", good, "own", "application/vnd.modnn+json"),
    ]


def test_the_fast_route_answers_as_the_documented_one(apps, engine: Engine) -> None:
    fast, slow = apps(max_batch_rows=100, first_training_days=1)
    other_id, other_token = _building(fast, "other")
    served = {"fast": _building(fast, "a"), "slow": _building(slow, "b")}
    run_ids: dict[str, dict[str, str]] = {"fast": {}, "slow": {}}
    for what, body, who, content_type in _catalogue(other_token):
        answers = []
        for name, client in (("fast", fast), ("slow", slow)):
            building_id, token = served[name]
            headers = {"none": {}, "own": {"Authorization": f"Bearer {token}"},
                       "other": {"Authorization": f"Bearer {other_token}"}, "admin": ADMIN, "admin-404": ADMIN,
                       "basic": {"Authorization": f"Basic {token}"},
                       "wrong": {"Authorization": "Bearer mgw_not-a-token"}}[who]
            if content_type is not None:
                headers = {**headers, "Content-Type": content_type}
            path_id = "0f0f0f0f-0000-4000-8000-000000000000" if who == "admin-404" else building_id
            response = client.post(f"/v1/buildings/{path_id}/decision", content=body, headers=headers)
            answers.append(_answer(response, building_id, run_ids[name]))
        assert answers[0] == answers[1], what
        assert (answers[0][0] == 200) == (what in _OK), (what, answers[0])
    _flush(fast)
    assert _stored(engine, served["fast"][0]) == _stored(engine, served["slow"][0])
    # The ones that must be refused were: only the good requests wrote and decided.
    rows, decided = _stored(engine, served["fast"][0])
    assert len(rows) == 96 + 2 and len(decided) == 3


_OK = {"a day, then the decision", "the same again", "one reading", "no readings", "readings omitted",
       "charset parameter", "the admin", "+json content type"}


def test_refused_readings_write_nothing_and_decide_nothing(apps, engine: Engine) -> None:
    client, _ = apps()
    building_id, token = _building(client, "a")
    headers = {"Authorization": f"Bearer {token}", **JSON}
    url = f"/v1/buildings/{building_id}/decision"
    day = readings_series(96, start=T0 + timedelta(minutes=15))
    assert client.post(url, content=_body(AT, day), headers=headers).status_code == 200
    _flush(client)
    before = _stored(engine, building_id)
    decisions_before = client.get("/metrics").text.count("modnn_decisions_total")
    bad_row = [reading(AT + timedelta(minutes=15)), reading(AT + timedelta(minutes=30), occupancy=1.5)]
    response = client.post(url, content=_body(AT + timedelta(minutes=30), bad_row), headers=headers)
    assert response.status_code == 422
    assert response.json()["error"]["details"][0] == {"row": 1, "field": "occupancy", "reason": "Input should be less than or equal to 1"}
    for at, rows, field in [
        (AT + timedelta(minutes=30), [reading(AT + timedelta(minutes=15)), reading(AT + timedelta(minutes=15))], "timestamp"),
        ("2024-06-02T00:37:00+00:00", [reading(AT + timedelta(minutes=15))], "at"),
        ("2024-06-02T00:30:00", [reading(AT + timedelta(minutes=15))], "at"),
    ]:
        response = client.post(url, content=_body(at, rows), headers=headers)
        assert response.status_code == 422, response.text
        assert response.json()["error"]["details"][0]["field"] == field, response.text
    for token_header, status in ((None, 401), ("Bearer mgw_not-a-token", 401)):
        h = JSON if token_header is None else {"Authorization": token_header, **JSON}
        assert client.post(url, content=_body(AT + timedelta(minutes=30), [reading(AT + timedelta(minutes=15))]),
                           headers=h).status_code == status
    other_id, _ = _building(client, "b")
    assert client.post(f"/v1/buildings/{other_id}/decision", content=_body(AT, [reading(AT)]),
                       headers=headers).status_code == 403
    assert client.post("/v1/buildings/0f0f0f0f-0000-4000-8000-000000000000/decision",
                       content=_body(AT, [reading(AT)]), headers={**ADMIN, **JSON}).status_code == 404
    _flush(client)
    assert _stored(engine, building_id) == before
    assert client.get("/metrics").text.count("modnn_decisions_total") == decisions_before
    with engine.connect() as conn:
        assert conn.execute(select(func.count()).select_from(Reading).where(Reading.building_id == other_id)).scalar_one() == 0


def test_the_budget_starts_after_the_readings(apps, monkeypatch: pytest.MonkeyPatch) -> None:
    """A slow write (a backlog) does not eat the decision's budget: the decision is the policy's."""
    import time

    import service.api.fastpath as fastpath

    client, _ = apps(decision_budget_ms=100.0)
    building_id, token = _building(client, "a")
    headers = {"Authorization": f"Bearer {token}", **JSON}
    ingest = fastpath.readings.ingest

    def slow_ingest(*args: Any, **kwargs: Any) -> Any:
        time.sleep(0.3)
        return ingest(*args, **kwargs)

    monkeypatch.setattr(fastpath.readings, "ingest", slow_ingest)
    response = client.post(f"/v1/buildings/{building_id}/decision",
                           content=_body(AT, readings_series(96, start=T0 + timedelta(minutes=15))), headers=headers)
    assert response.status_code == 200, response.text
    assert response.json()["source"] == "policy", response.json()["reason"]


def _down(*_args: Any, **_kwargs: Any) -> Any:
    raise OperationalError("SELECT 1", {}, Exception("server closed the connection"))


@pytest.mark.parametrize("part", ["readings", "decision"])
def test_a_database_error_is_the_readings_503(apps, engine: Engine, monkeypatch: pytest.MonkeyPatch, part: str) -> None:
    """The database away while the readings are written, or while deciding after they were: the
    readings route's 503 (retrying the same request is safe), from the fast path and the documented route."""
    import service.api.fastpath as fastpath
    from service.domain import decisions as decisions_domain

    readings_503 = unavailable_message("POST", "/v1/buildings/{building_id}/readings")
    assert unavailable_message("POST", PATH) == readings_503 and "retrying the same request is safe" in readings_503
    client, _ = apps()
    building_id, token = _building(client, "a")
    monkeypatch.setattr(*((fastpath.readings, "ingest") if part == "readings" else (decisions_domain, "decide")), _down)
    for headers in ({"Authorization": f"Bearer {token}"}, ADMIN):
        response = client.post(f"/v1/buildings/{building_id}/decision", content=_body(AT, [reading(AT)]),
                               headers={**headers, **JSON})
        assert response.status_code == 503, response.text
        assert response.headers["Retry-After"] == "5"
        assert response.json()["error"] == {"code": "database_unavailable", "message": readings_503, "details": []}
    _flush(client)
    rows, decided = _stored(engine, building_id)
    assert len(rows) == (0 if part == "readings" else 1) and decided == []


def test_the_route_is_documented(apps) -> None:
    client, _ = apps()
    document = client.get("/openapi.json").json()
    operation = document["paths"][PATH]["post"]
    assert set(operation["responses"]) >= {"200", "401", "403", "404", "413", "422", "503"}
    schemas = document["components"]["schemas"]
    assert schemas["DecisionRequest"]["properties"]["readings"]["maxItems"] == client.app.state.settings.max_batch_rows
    assert schemas["DecisionRequest"]["required"] == ["at"]
    assert {"readings", "training_run", "plan", "source"} <= set(schemas["DecisionIngestPublic"]["properties"])
