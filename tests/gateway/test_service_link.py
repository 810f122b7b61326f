"""The gateway's HTTP side (gateway.runner.ServiceLink) request by request, against httpx.MockTransport.

The common interval (a reading, an empty spool) is ONE request, the reading with the decision's
(POST .../decision); a refused reading is counted and the decision asked alone; a service away spools
the reading, and the next interval delivers the spool first and asks GET .../decision; after a
training run waited for, the decision is asked again.
"""

from __future__ import annotations

import json
from datetime import UTC, datetime, timedelta
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import httpx

from gateway.client import ServiceClient, ServiceError
from gateway.runner import ServiceLink, Stats

T0 = datetime(2024, 6, 1, 12, 0, tzinfo=UTC)


def _reading(t: datetime) -> dict[str, Any]:
    return {"timestamp": t.isoformat(), "zone_temp_c": 24.0, "outdoor_temp_c": 30.0, "solar_w_m2": 500.0,
            "occupancy": 1.0, "hvac_power_w": -1000.0, "supply_airflow_m3s": 0.08}


def _link(tmp_path: Path, answer: Any, *, wait_for_training: bool = False) -> tuple[ServiceLink, list[httpx.Request]]:
    seen: list[httpx.Request] = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        return answer(request, seen)

    cfg = SimpleNamespace(service_url="http://svc", building_id="b1", token="tok", timeout_s=1.0, batch_size=1000,
                          spool=tmp_path / "spool.jsonl", wait_for_training=wait_for_training, training_wait_max_s=5.0)
    client = ServiceClient("http://svc", "b1", "tok", transport=httpx.MockTransport(handler))
    link = ServiceLink(cfg, client)  # type: ignore[arg-type]
    link.stats = Stats()
    return link, seen


def _decision(request: httpx.Request, **extra: Any) -> dict[str, Any]:
    at = request.url.params.get("at") or json.loads(request.content)["at"]
    return {"timestamp": at, "valid_until": at, "supply_airflow_m3s": 0.1, "setpoint_c": 24.0, "source": "policy",
            "reason": "champion v1", **extra}


def _calls(seen: list[httpx.Request]) -> list[tuple[str, str]]:
    return [(r.method, r.url.path.rsplit("/", 1)[-1]) for r in seen]


def test_an_interval_is_one_request(tmp_path: Path) -> None:
    def answer(request: httpx.Request, _seen: list) -> httpx.Response:
        return httpx.Response(200, json=_decision(request, readings={"inserted": 1}, training_run=None))

    link, seen = _link(tmp_path, answer)
    delivered, body = link.step(_reading(T0), T0)
    assert delivered == "posted" and isinstance(body, dict) and body["source"] == "policy"
    assert _calls(seen) == [("POST", "decision")]
    assert json.loads(seen[0].content) == {"at": T0.isoformat(), "readings": [_reading(T0)]}
    assert link.stats is not None and link.stats.readings_posted == 1


def test_a_refused_reading_is_counted_and_the_decision_asked_alone(tmp_path: Path) -> None:
    def answer(request: httpx.Request, _seen: list) -> httpx.Response:
        if request.method == "POST":
            return httpx.Response(422, json={"error": {"code": "validation_error", "message": "x", "details": []}})
        return httpx.Response(200, json=_decision(request))

    link, seen = _link(tmp_path, answer)
    delivered, body = link.step(_reading(T0), T0)
    assert delivered == "refused" and isinstance(body, dict) and body["source"] == "policy"
    assert _calls(seen) == [("POST", "decision"), ("GET", "decision")]
    assert link.stats is not None and link.stats.readings_rejected_service == 1 and not link.spool.path.exists()


def test_a_service_away_spools_the_reading_and_the_spool_goes_first(tmp_path: Path) -> None:
    away = {"on": True}

    def answer(request: httpx.Request, _seen: list) -> httpx.Response:
        if away["on"]:
            return httpx.Response(503, json={"error": {"code": "database_unavailable", "message": "x", "details": []}})
        if request.url.path.endswith("/readings"):
            return httpx.Response(200, json={"inserted": len(json.loads(request.content)["readings"])})
        return httpx.Response(200, json=_decision(request))

    link, seen = _link(tmp_path, answer)
    delivered, body = link.step(_reading(T0), T0)
    assert delivered == "buffered" and isinstance(body, ServiceError) and body.status == 503
    assert _calls(seen) == [("POST", "decision")]  # one request, one failure
    away["on"] = False
    later = T0 + timedelta(minutes=15)
    delivered, body = link.step(_reading(later), later)
    assert delivered == "posted" and isinstance(body, dict)
    assert _calls(seen[1:]) == [("POST", "readings"), ("GET", "decision")]
    assert [r["timestamp"] for r in json.loads(seen[1].content)["readings"]] == [T0.isoformat(), later.isoformat()]
    assert not link.spool.path.exists() or link.waiting() == 0


def test_after_a_training_run_waited_for_the_decision_is_asked_again(tmp_path: Path) -> None:
    def answer(request: httpx.Request, seen: list) -> httpx.Response:
        if "training-runs" in request.url.path:
            return httpx.Response(200, json={"id": 3, "status": "succeeded"})
        if request.method == "POST":
            return httpx.Response(200, json=_decision(request, reason="made before the run", readings={"inserted": 1},
                                                      training_run={"id": 3, "status": "running"}))
        return httpx.Response(200, json=_decision(request))

    link, seen = _link(tmp_path, answer, wait_for_training=True)
    delivered, body = link.step(_reading(T0), T0)
    assert delivered == "posted" and isinstance(body, dict) and body["reason"] == "champion v1"
    assert _calls(seen) == [("POST", "decision"), ("GET", "3"), ("GET", "decision")]
    assert link.stats is not None and link.stats.training_waits == 1
