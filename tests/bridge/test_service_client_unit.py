"""Service controller logic without EnergyPlus: httpx.MockTransport answers, one decide() at a time."""

from __future__ import annotations

import json
from collections.abc import Callable
from datetime import datetime, timedelta, timezone

import httpx
import pytest

from simulator_bridge.controllers import BaselineController, StepContext
from simulator_bridge.service_client import ServiceClient, ServiceController
from simulator_bridge.weather import read_epw, resolve_weather

TZ = timezone(timedelta(hours=-7))
T0 = datetime(2017, 7, 1, 12, 0, tzinfo=TZ)


def reading(ts: datetime) -> dict:
    return {
        "timestamp": ts.isoformat(),
        "zone_temp_c": 25.0,
        "outdoor_temp_c": 30.0,
        "solar_w_m2": 500.0,
        "occupancy": 1.0,
        "hvac_power_w": -1000.0,
        "supply_airflow_m3s": 0.08,
    }


def decision(at: str, **overrides: object) -> dict:
    body = {
        "timestamp": at,
        "valid_until": (datetime.fromisoformat(at) + timedelta(minutes=15)).isoformat(),
        "supply_airflow_m3s": 0.05,
        "setpoint_c": 24.0,
        "source": "policy",
        "reason": "champion v1",
    }
    body.update(overrides)
    return body


def controller(handler: Callable[[httpx.Request], httpx.Response]) -> tuple[ServiceController, list]:
    seen: list[httpx.Request] = []

    def record(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        return handler(request)

    client = ServiceClient("http://svc", "b 1", "tok", transport=httpx.MockTransport(record))
    ctl = ServiceController(
        client, weather=read_epw(resolve_weather("usa_co_denver")), baseline=BaselineController()
    )
    return ctl, seen


def ctx(zone_temp_c: float = 25.0) -> StepContext:
    return StepContext(T0, zone_temp_c, 24.0, True, 0.0)


def asked_at(request: httpx.Request) -> str:
    """The decision's ``at``: GET's query parameter, or POST's body."""
    return request.url.params.get("at") or json.loads(request.content)["at"]


def readings_of(request: httpx.Request) -> list[dict]:
    """The readings a request carries (POST .../readings, POST .../decision)."""
    return json.loads(request.content).get("readings", []) if request.method == "POST" else []


def ok_handler(**decision_overrides: object) -> Callable[[httpx.Request], httpx.Response]:
    def handler(request: httpx.Request) -> httpx.Response:
        if request.url.path.endswith("/decision"):
            body = decision(asked_at(request), **decision_overrides)
            if request.method == "POST":
                body.update(readings={"inserted": len(readings_of(request)), "updated": 0, "unchanged": 0},
                            training_run=None)
            return httpx.Response(200, json=body)
        return httpx.Response(200, json={"inserted": 1, "updated": 0, "unchanged": 0})

    return handler


def test_one_step_posts_the_forecast_then_the_reading_with_the_decision_request_for_t() -> None:
    ctl, seen = controller(ok_handler())
    ctl.on_reading(reading(T0))  # the interval that ended at t
    d = ctl.decide(ctx())
    assert (d.source, d.supply_airflow_m3s, d.reason) == ("service-policy", 0.05, "champion v1")
    assert [(r.method, r.url.raw_path.split(b"?")[0]) for r in seen] == [
        ("POST", b"/v1/buildings/b%201/forecasts"),  # the building id is URL-encoded
        ("POST", b"/v1/buildings/b%201/decision"),  # one request: the reading, then the decision
    ]
    assert all(r.headers["Authorization"] == "Bearer tok" for r in seen)
    assert json.loads(seen[1].content) == {"at": "2017-07-01T12:00:00-07:00", "readings": [reading(T0)]}
    forecast = json.loads(seen[0].content)
    assert forecast["issued_at"] == T0.isoformat() and len(forecast["points"]) == 96
    assert ctl.buffer == type(ctl.buffer)() and ctl.readings_sent == 1
    # The next interval: its reading and the decision, one request (no forecast due).
    ctl.on_reading(reading(T0 + timedelta(minutes=15)))
    ctl.decide(StepContext(T0 + timedelta(minutes=15), 25.0, 24.0, True, 0.0))
    assert [(r.method, r.url.path.rsplit("/", 1)[-1]) for r in seen[2:]] == [("POST", "decision")]


def test_the_get_asks_for_the_interval_starting_at_t() -> None:
    ctl, seen = controller(ok_handler())
    assert ctl.client.get_decision(T0)["source"] == "policy"
    assert b"at=2017-07-01T12%3A00%3A00-07%3A00" in seen[0].url.raw_path
    assert seen[0].url.params["at"] == "2017-07-01T12:00:00-07:00"


@pytest.mark.parametrize(("value", "applied"), [(0.5, 0.16), (-0.2, 0.0), (0.1, 0.1)])
def test_airflow_is_clipped(value: float, applied: float) -> None:
    ctl, _ = controller(ok_handler(supply_airflow_m3s=value))
    assert ctl.decide(ctx()).supply_airflow_m3s == applied


@pytest.mark.parametrize(
    ("handler", "kind"),
    [
        (lambda r: httpx.Response(200, content=b"<html>"), "bad_response"),
        (lambda r: httpx.Response(200, json=[1, 2]), "bad_response"),
        (lambda r: httpx.Response(502, text="bad gateway"), "http_502"),
        (lambda r: (_ for _ in ()).throw(httpx.ReadTimeout("slow")), "timeout"),
        (lambda r: (_ for _ in ()).throw(httpx.ConnectError("refused")), "connect"),
        (lambda r: (_ for _ in ()).throw(httpx.DecodingError("gzip")), "bad_response"),
    ],
)
def test_failures_fall_back_to_the_local_baseline_and_keep_the_reading(handler, kind: str) -> None:
    ctl, _ = controller(handler)
    ctl.on_reading(reading(T0))
    d = ctl.decide(ctx(zone_temp_c=25.0))
    assert d.source == "local-baseline" and d.supply_airflow_m3s == 0.16  # 25 > 24.25: on
    assert d.reason == f"service unavailable: {kind}"
    assert ctl.errors == {kind: 1} and len(ctl.buffer) == 1


@pytest.mark.parametrize(
    "overrides",
    [
        {"supply_airflow_m3s": None},
        {"supply_airflow_m3s": "fast"},
        {"supply_airflow_m3s": True},
        {"valid_until": "2017-07-01T11:00:00-07:00"},  # stale: ended before the step
        {"valid_until": "yesterday"},
    ],
)
def test_unusable_decisions_fall_back(overrides: dict) -> None:
    ctl, _ = controller(ok_handler(**overrides))
    d = ctl.decide(ctx())
    assert d.source == "local-baseline"


def test_fallback_source_and_utc_valid_until() -> None:
    ctl, _ = controller(
        ok_handler(source="fallback", valid_until="2017-07-01T19:15:00Z", reason="no_champion")
    )
    d = ctl.decide(ctx())
    assert (d.source, d.reason) == ("service-fallback", "no_champion")


def test_the_plan_s_predictions_and_planned_power_are_kept() -> None:
    plan = [{"predicted_zone_temp_c": 24.0 + 0.01 * k, "hvac_power_w": -900.0 + k} for k in range(96)]
    plan[15]["predicted_zone_temp_c"] = None  # a step without a prediction stays empty
    d = controller(ok_handler(plan=plan))[0].decide(ctx())
    assert d.predicted_zone_temp_c == (24.0, 24.03, None)  # 1, 4 and 16 steps ahead
    assert d.planned_power_w == -900.0
    none = controller(ok_handler())[0].decide(ctx())  # a fallback has no plan
    assert none.predicted_zone_temp_c == () and none.planned_power_w is None


def test_rejected_readings_are_dropped_and_counted_not_resent_forever() -> None:
    def handler(request: httpx.Request) -> httpx.Response:
        if readings_of(request):
            return httpx.Response(
                422, json={"error": {"code": "validation_error", "message": "x", "details": []}}
            )
        return ok_handler()(request)

    ctl, seen = controller(handler)
    ctl.on_reading(reading(T0))
    d = ctl.decide(ctx())
    assert d.source == "service-policy"
    assert ctl.readings_rejected == 1 and not ctl.buffer and ctl.readings_sent == 0
    # Refused with the decision's request (nothing stored, nothing decided): the decision asked alone.
    assert [(r.method, r.url.path.rsplit("/", 1)[-1]) for r in seen[1:]] == [("POST", "decision"), ("GET", "decision")]


def test_413_halves_the_batch_size() -> None:
    sizes: list[int] = []

    def handler(request: httpx.Request) -> httpx.Response:
        n = len(readings_of(request))
        if n:
            sizes.append(n)
            if n > 300:
                return httpx.Response(
                    413, json={"error": {"code": "too_large", "message": "", "details": []}}
                )
            if request.url.path.endswith("/readings"):
                return httpx.Response(200, json={"inserted": n})
        return ok_handler()(request)

    ctl, _ = controller(handler)
    for k in range(1000):
        ctl.on_reading(reading(T0 - timedelta(minutes=15 * (1000 - k))))
    assert ctl.decide(ctx()).source == "local-baseline"  # 1000 with the decision -> 413
    assert ctl.decide(ctx()).source == "local-baseline"  # probe 1, then 499 (all but a batch of 500) -> 413
    # probe 1, then 250 + 250 + 248 oldest first, and the newest 250 with the decision
    assert ctl.decide(ctx()).source == "service-policy"
    assert ctl.batch_size == 250 and not ctl.buffer and ctl.readings_sent == 1000
    assert sizes == [1000, 1, 499, 1, 250, 250, 248, 250]


def test_training_run_is_ignored_without_the_wait_option() -> None:
    def handler(request: httpx.Request) -> httpx.Response:
        assert "training-runs" not in request.url.path
        if request.url.path.endswith("/decision"):
            return httpx.Response(200, json={**decision(asked_at(request)), "readings": {"inserted": 1},
                                             "training_run": {"id": 3, "status": "running"}})
        return ok_handler()(request)

    ctl, _ = controller(handler)
    ctl.on_reading(reading(T0))
    assert ctl.decide(ctx()).source == "service-policy"
    assert ctl.training_waits == 0


def waiting_controller(decisions: list[dict]) -> tuple[ServiceController, list[httpx.Request]]:
    """A controller that waits for training, a run 3 (the first POST's) that has just succeeded, and
    ``decisions`` in turn."""
    seen: list[httpx.Request] = []
    answers = iter(decisions)

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        if "training-runs" in request.url.path:
            return httpx.Response(200, json={"id": 3, "status": "succeeded"})
        if request.url.path.endswith("/decision"):
            body = decision(asked_at(request), **next(answers))
            if request.method == "POST":  # the run is the first POST's (its readings completed the span)
                first = sum(r.method == "POST" and r.url.path.endswith("/decision") for r in seen) == 1
                body.update(readings={"inserted": 1}, training_run={"id": 3, "status": "running"} if first else None)
            return httpx.Response(200, json=body)
        return httpx.Response(200, json={"inserted": 1, "updated": 0, "unchanged": 0})

    client = ServiceClient("http://svc", "b1", "tok", transport=httpx.MockTransport(handler))
    ctl = ServiceController(client, weather=read_epw(resolve_weather("usa_co_denver")), baseline=BaselineController(),
                            wait_for_training=True, training_poll_s=0.0, sleep=lambda s: None)
    return ctl, seen


LOADING = {"source": "fallback", "reason": "model_loading: champion v1 is being loaded"}


def test_after_a_waited_for_run_a_loading_champion_is_asked_again_until_it_serves() -> None:
    # The decision made with the readings, before the run (discarded), then the ones asked after it.
    ctl, seen = waiting_controller([{"reason": "made before the run"}, LOADING, LOADING, {}, LOADING])
    ctl.on_reading(reading(T0))
    d = ctl.decide(ctx())
    assert (d.source, d.reason) == ("service-policy", "champion v1")
    assert ctl.training_waits == 1 and ctl.champion_waits == 2
    asked = [r.method for r in seen if r.url.path.endswith("/decision")]
    assert asked == ["POST", "GET", "GET", "GET"]
    # Only the decisions right after the run wait: a later model_loading is applied as it comes.
    ctl.on_reading(reading(T0 + timedelta(minutes=15)))
    later = ctl.decide(StepContext(T0 + timedelta(minutes=15), 25.0, 24.0, True, 0.0))
    assert later.source == "service-fallback" and later.reason.startswith("model_loading")
    assert ctl.champion_waits == 2


def test_the_wait_for_a_loading_champion_is_bounded() -> None:
    ctl, _ = waiting_controller([LOADING] * 1000)
    clock = iter(range(0, 10**6, 5))  # 5 s per reading of the clock
    ctl._clock = lambda: float(next(clock))
    ctl.on_reading(reading(T0))
    d = ctl.decide(ctx())
    assert d.source == "service-fallback" and d.reason.startswith("model_loading")
    assert 0 < ctl.champion_waits <= 13  # 60 s at 5 s a look
