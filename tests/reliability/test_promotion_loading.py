"""Model loading after a promotion, on a real ``modnn serve`` (docs/reliability.md "Model loading after a promotion").

A gateway asks for decisions one after the other over one keep-alive connection (http.client, as the
bridge's and the gateway's client) while the admin changes the champion through the API:

- right after a promotion every answer is the fallback (``model_loading``) while the new champion
  loads, then its control law's plan, and no decision waits for the load: each is answered, by the
  server's own clock (its request histogram, /metrics), well inside the decision budget;
- the new champion plans soon after the promotion, and again after promote v2, roll back to v1,
  promote v2 (a second load of the same version). The champion cache holds one control law
  (MODNN_CHAMPION_CACHE_SIZE=1), so each change of champion loads its version for real.

The targets (every decision within 50 ms, the first plan within 5 s, a second load within 1 s) are
measured, printed (``-s``) and reported in docs/reliability.md, not asserted: a timed bound that tight
fails on a noisy machine. The bounds asserted are the ones a decision that waited for a load, or a
load that hung, would break.

The building is test_fuzz_api's: the RC fake's ten days of readings and a tiny trained ModNN as v1
champion, with v2 a candidate copy.
"""

from __future__ import annotations

import http.client
import json
import re
import statistics
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import quote

import httpx
import pytest

from service.storage.db import make_engine
from tests.conftest import ADMIN_TOKEN
from tests.procs import ServeProcess, service_env
from tests.reliability.test_fuzz_api import seed, trained  # noqa: F401  (trained: a fixture)

ADMIN = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
DECISION_ROUTE = "/v1/buildings/{building_id}/decision"
TARGET_S = 0.05  # the target for every decision, by the server's clock (a bucket of its request histogram)
BOUND_S = 0.25  # asserted: half the 500 ms decision budget (a bucket too), which a wait for a load breaks
TO_POLICY_S = 30.0  # asserted: the new champion's first plan after its promotion (the target: 5 s)
SECOND_LOAD_TARGET_S = 1.0  # the target for the same version loaded again in the same process
AFTER_POLICY = 30  # decisions asked once the new champion plans (its planner's first calls)


@pytest.fixture
def served(tmp_path: Path, trained: Any, rc_records: list[dict[str, Any]]) -> Iterator[dict[str, Any]]:  # noqa: F811
    url = f"sqlite:///{tmp_path / 'loading.db'}"
    env = service_env(url, ADMIN_TOKEN, MODNN_SCHEDULER_IN_PROCESS="false", MODNN_RATE_LIMIT_PER_S="0",
                      MODNN_CHAMPION_CACHE_SIZE="1")
    with ServeProcess(env, tmp_path / "serve.log", ready_path="/readyz") as api:
        engine = make_engine(url)
        try:
            yield {"base": api.base, "port": api.port, "log": api.log, "at": rc_records[-1]["timestamp"],
                   **seed(engine, trained, rc_records)}
        finally:
            engine.dispose()


def decision_histogram(admin: httpx.Client, bound_s: float) -> tuple[float, float]:
    """(decisions answered within ``bound_s``, decisions answered) so far, from the server's /metrics."""
    text = admin.get("/metrics").text
    route = re.escape(f'method="GET",route="{DECISION_ROUTE}"')
    within = re.search(rf'^modnn_http_request_duration_seconds_bucket{{{route},le="{bound_s}"}} (\S+)$', text, re.M)
    count = re.search(rf"^modnn_http_request_duration_seconds_count{{{route}}} (\S+)$", text, re.M)
    return (float(within.group(1)), float(count.group(1))) if within and count else (0.0, 0.0)


class Gateway:
    """Decisions for one interval over one keep-alive connection; each one's client latency and answer."""

    def __init__(self, served: dict[str, Any]) -> None:
        self.conn = http.client.HTTPConnection("127.0.0.1", served["port"], timeout=10)
        self.target = f"/v1/buildings/{served['building_id']}/decision?at={quote(served['at'], safe='')}"
        self.headers = {**served["gateway"], "Accept": "application/json"}

    def decide(self) -> tuple[float, float, dict[str, Any]]:
        """(monotonic time answered, client latency in s, the decision's body)."""
        t = time.perf_counter()
        self.conn.request("GET", self.target, headers=self.headers)
        response = self.conn.getresponse()
        body = response.read()
        latency = time.perf_counter() - t
        assert response.status == 200, body[:300]
        return time.monotonic(), latency, json.loads(body)

    def until_policy(self, version: int, since: float, timeout_s: float = 30.0) -> list[tuple[float, float, dict[str, Any]]]:
        """Decide until ``version``'s control law answers, then AFTER_POLICY more; every answer."""
        seen: list[tuple[float, float, dict[str, Any]]] = []
        after = None
        while after is None or len(seen) < after:
            seen.append(self.decide())
            body = seen[-1][2]
            if after is None and body["source"] == "policy" and body["model_version"] == version:
                after = len(seen) + AFTER_POLICY
            assert time.monotonic() - since < timeout_s, f"v{version} not served in {timeout_s} s: {body['reason']}"
        return seen


def change_champion(admin: httpx.Client, gateway: Gateway, building: str, action: str, version: int) -> dict[str, Any]:
    """Promote ``version`` (or roll back to it) while the gateway decides; what the decisions were."""
    within0, count0 = decision_histogram(admin, BOUND_S)
    target0, _ = decision_histogram(admin, TARGET_S)
    t0 = time.monotonic()
    path = f"/v1/buildings/{building}/models/{version}/promote" if action == "promote" else f"/v1/buildings/{building}/rollback"
    response = admin.post(path, json={"reason": f"{action} v{version}: loading test"})
    assert response.status_code == 200 and response.json()["version"] == version, response.text
    seen = gateway.until_policy(version, since=t0)
    time.sleep(0.1)  # the server times a request after its last byte is sent: let it count the last one
    within, count = decision_histogram(admin, BOUND_S)
    target, _ = decision_histogram(admin, TARGET_S)
    first = next(t for t, _, body in seen if body["source"] == "policy")
    for _, _, body in seen:  # the fallback while the new champion loads, then its plans: nothing else
        assert (body["source"], body["model_version"]) == ("policy", version) or body["reason"].startswith(
            f"model_loading: champion v{version}"), body["reason"]
    latencies = [latency for _, latency, _ in seen]
    outcome = {
        "action": f"{action} v{version}", "decisions": len(seen), "server_within": within - within0,
        "server_count": count - count0, "server_within_target": target - target0, "to_policy_s": first - t0,
        "loading": sum(body["source"] == "fallback" for _, _, body in seen),
        "client_median_ms": statistics.median(latencies) * 1000, "client_max_ms": max(latencies) * 1000,
    }
    print(outcome)  # shown with -s
    return outcome


def test_decisions_stay_fast_while_a_promoted_champion_loads(served: dict[str, Any]) -> None:
    gateway = Gateway(served)
    with httpx.Client(base_url=served["base"], headers=ADMIN, timeout=30) as admin:
        # v1 as the process's first champion (its load also pays the process's cold start), then
        # settled: the promotions below find a process that has served for a while.
        t0 = time.monotonic()
        gateway.until_policy(1, since=t0, timeout_s=60)
        print(f"v1, the process's first champion, served after {time.monotonic() - t0:.2f} s")
        outcomes = [change_champion(admin, gateway, served["building_id"], action, version)
                    for action, version in (("promote", 2), ("rollback", 1), ("promote", 2))]
    for outcome in outcomes:
        # Every decision of the window, the fallbacks and the first plans included, by the server's clock.
        assert outcome["server_count"] == outcome["decisions"], outcome
        assert outcome["server_within"] == outcome["server_count"], outcome
        assert outcome["to_policy_s"] <= TO_POLICY_S, outcome
        assert outcome["client_median_ms"] <= BOUND_S * 1000, outcome
        met = (outcome["server_within_target"] == outcome["server_count"]
               and outcome["to_policy_s"] <= (SECOND_LOAD_TARGET_S if outcome is outcomes[2] else 5.0))
        print(f"{outcome['action']}: targets {'met' if met else 'NOT met'}")
    assert "internal_error" not in served["log"](), served["log"]()[-4000:]
