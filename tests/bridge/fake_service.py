"""A small stand-in for the service's gateway endpoints, on a real socket (stdlib http.server).

It speaks the bridge's contract (docs/architecture.md): readings, forecasts,
decision (GET, and POST with the readings), training runs, with a bearer token. It can stall or fail chosen
steps (a step is named by its control point `t`: the decision's `at`, the last
reading's timestamp of the readings batch posted at t, the forecast's
issued_at; a stall or failure of readings happens once per step; an outage
window uses the latest time any request showed, the bridge's clock), stores
readings only when it answers 200, and counts every stored
timestamp, so a test can check that each reading arrived exactly once.

Run it by hand for timing the bridge through HTTP (any building id and token):
    python -m tests.bridge.fake_service --port 8765            # this stdlib server
    python -m tests.bridge.fake_service --port 8765 --uvicorn  # a bare ASGI app under uvicorn
"""

from __future__ import annotations

import argparse
import json
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from datetime import datetime, timedelta
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any
from urllib.parse import parse_qs, urlparse

STEP = timedelta(minutes=15)


@dataclass
class Behaviour:
    """Which steps misbehave, keyed by the control point t (ISO 8601 strings)."""

    stall_decision_at: set[str] = field(default_factory=set)  # sleep stall_s, then answer (too late; POST: 503)
    fail_decision_at: set[str] = field(default_factory=set)  # HTTP 500
    stall_readings_at: set[str] = field(default_factory=set)  # sleep, then 503, nothing stored
    fail_readings_at: set[str] = field(default_factory=set)  # 503 once, nothing stored
    down_from: datetime | None = None  # every request of steps in [down_from, down_until) -> 503
    down_until: datetime | None = None
    down_all: bool = False  # every request -> 503 while set (tests flip it from the bridge's progress hook)
    stall_s: float = 0.5
    fallback_hours: set[int] = field(default_factory=set)  # decisions at these hours say source=fallback
    training_run_at: str | None = None  # readings response of this step reports a queued training run
    training_polls_running: int = 2  # GET training-runs answers "running" this many times, then "succeeded"


def airflow_for(at: datetime) -> float:
    """The fake policy: a distinct airflow per interval, so tests can see which interval got which decision."""
    k = (at.hour * 4 + at.minute // 15) % 9
    return round(0.02 * k, 4)  # 0 .. 0.16


class FakeService:
    """Threaded HTTP/1.1 server with keep-alive; records what it received."""

    def __init__(
        self, *, token: str = "gw-token", building_id: str = "b1", behaviour: Behaviour | None = None
    ) -> None:
        self.token = token
        self.building_id = building_id
        self.behaviour = behaviour or Behaviour()
        self.lock = threading.Lock()
        self.stored: Counter[str] = Counter()  # reading timestamp -> times stored with a 200
        self.readings: dict[str, dict[str, Any]] = {}
        self.forecasts: list[dict[str, Any]] = []
        self.decision_requests: list[str] = []
        self.log: list[tuple[float, str, str, int]] = []  # (time, method, path, status)
        self.connections = 0
        self.clock: datetime | None = None  # the latest timestamp any request carried
        self.batch_sizes: list[int] = []
        self.training_polls = 0
        self._failed_once: set[str] = set()
        outer = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"  # keep-alive
            disable_nagle_algorithm = True  # else ~43 ms per keep-alive response (TESTBED.md)

            def setup(self) -> None:
                super().setup()
                with outer.lock:
                    outer.connections += 1

            def log_message(self, *args: Any) -> None:
                pass

            def _send(self, status: int, body: dict[str, Any]) -> None:
                data = json.dumps(body).encode()
                try:
                    self.send_response(status)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(data)))
                    self.end_headers()
                    self.wfile.write(data)
                except (BrokenPipeError, ConnectionResetError):
                    pass  # the client timed out and went away
                with outer.lock:
                    outer.log.append((time.monotonic(), self.command, self.path, status))

            def _body(self) -> dict[str, Any]:
                length = int(self.headers.get("Content-Length") or 0)
                return json.loads(self.rfile.read(length) or b"{}")

            def _route(self) -> str | None:
                if self.headers.get("Authorization") != f"Bearer {outer.token}":
                    self._send(
                        401, {"error": {"code": "unauthorized", "message": "bad token", "details": []}}
                    )
                    return None
                prefix = f"/v1/buildings/{outer.building_id}"
                path = urlparse(self.path).path
                if not path.startswith(prefix):
                    self._send(404, {"error": {"code": "not_found", "message": path, "details": []}})
                    return None
                return path[len(prefix) :]

            def do_POST(self) -> None:  # noqa: N802
                body = self._body()
                route = self._route()
                if route is None:
                    return
                if route == "/readings":
                    self._send(*self._readings(body))
                elif route == "/decision":
                    self._send(*self._readings_then_decision(body))
                elif route == "/forecasts":
                    if outer._down(body["issued_at"]):
                        self._send(503, {"error": {"code": "unavailable", "message": "down", "details": []}})
                        return
                    with outer.lock:
                        outer.forecasts.append(body)
                    self._send(200, {"inserted": len(body["points"]), "updated": 0, "unchanged": 0})
                else:
                    self._send(404, {"error": {"code": "not_found", "message": route, "details": []}})

            def _readings(self, body: dict[str, Any]) -> tuple[int, dict[str, Any]]:
                rows = body["readings"]
                with outer.lock:
                    outer.batch_sizes.append(len(rows))
                if len(rows) > 1000:
                    return 413, {"error": {"code": "too_large", "message": "batch", "details": []}}
                t = rows[-1]["timestamp"]
                b = outer.behaviour
                first_time = t not in outer._failed_once
                if t in b.stall_readings_at and first_time:
                    outer._failed_once.add(t)
                    time.sleep(b.stall_s)
                    return 503, {"error": {"code": "unavailable", "message": "stalled", "details": []}}
                if t in b.fail_readings_at and first_time:
                    outer._failed_once.add(t)
                    return 503, {"error": {"code": "unavailable", "message": "failed", "details": []}}
                if outer._down(max(r["timestamp"] for r in rows)):
                    return 503, {"error": {"code": "unavailable", "message": "down", "details": []}}
                with outer.lock:
                    for r in rows:
                        outer.stored[r["timestamp"]] += 1
                        outer.readings[r["timestamp"]] = r
                training = {"id": 7, "status": "queued"} if t == b.training_run_at else None
                return 200, {"inserted": len(rows), "updated": 0, "unchanged": 0, "training_run": training}

            def do_GET(self) -> None:  # noqa: N802
                route = self._route()
                if route is None:
                    return
                if route == "/decision":
                    at_text = parse_qs(urlparse(self.path).query)["at"][0]
                    self._send(*self._decision(at_text))
                elif route.startswith("/training-runs/"):
                    with outer.lock:
                        outer.training_polls += 1
                        polls = outer.training_polls
                    status = "running" if polls <= outer.behaviour.training_polls_running else "succeeded"
                    self._send(200, {"id": int(route.rsplit("/", 1)[1]), "status": status})
                else:
                    self._send(404, {"error": {"code": "not_found", "message": route, "details": []}})

            def _decision(self, at_text: str, *, stalled_answer: bool = True) -> tuple[int, dict[str, Any]]:
                b = outer.behaviour
                with outer.lock:
                    outer.decision_requests.append(at_text)
                if at_text in b.stall_decision_at:
                    time.sleep(b.stall_s)
                    if not stalled_answer:
                        return 503, {"error": {"code": "unavailable", "message": "stalled", "details": []}}
                if at_text in b.fail_decision_at:
                    return 500, {"error": {"code": "internal", "message": "boom", "details": []}}
                if outer._down(at_text):
                    return 503, {"error": {"code": "unavailable", "message": "down", "details": []}}
                at = datetime.fromisoformat(at_text)
                fallback = at.hour in b.fallback_hours
                return (
                    200,
                    {
                        "building_id": outer.building_id,
                        "timestamp": at_text,
                        "valid_until": (at + STEP).isoformat(),
                        "supply_airflow_m3s": 0.16 if fallback else airflow_for(at),
                        "setpoint_c": 24.0,
                        "hvac_power_w": 0.0,
                        "source": "fallback" if fallback else "policy",
                        "model_version": None if fallback else 3,
                        "reason": "no champion" if fallback else "champion v3",
                        "plan": [],
                    },
                )

            def _readings_then_decision(self, body: dict[str, Any]) -> tuple[int, dict[str, Any]]:
                """POST /decision: the decision's failures first (a stalled one answers 503, too late),
                then the readings as POST /readings, then the decision: nothing stored unless it answers 200."""
                status, decided = self._decision(body["at"], stalled_answer=False)
                if status != 200:
                    return status, decided
                if not body.get("readings"):
                    return 200, {**decided, "readings": {"inserted": 0, "updated": 0, "unchanged": 0},
                                 "training_run": None}
                status, answer = self._readings(body)
                if status != 200:
                    return status, answer
                run = answer.pop("training_run")
                return 200, {**decided, "readings": answer, "training_run": run}

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.server.daemon_threads = True
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)

    def _down(self, t_text: str) -> bool:
        """Whether the service is down at the bridge's current step (the latest time it has shown us)."""
        b = self.behaviour
        if b.down_all:
            return True
        with self.lock:
            t = datetime.fromisoformat(t_text)
            self.clock = t if self.clock is None else max(self.clock, t)
            now = self.clock
        if b.down_from is None or b.down_until is None:
            return False
        return b.down_from <= now < b.down_until

    @property
    def url(self) -> str:
        host, port = self.server.server_address[:2]
        return f"http://{host}:{port}"

    def __enter__(self) -> FakeService:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.shutdown()
        self.server.server_close()


async def trivial_asgi_app(scope: dict, receive: Any, send: Any) -> None:
    """A bare ASGI app (no framework) answering readings, forecasts and decisions: for timing under uvicorn."""
    if scope["type"] != "http":
        return
    more = True
    while more:  # drain the request body
        message = await receive()
        more = message.get("more_body", False)
    path = scope["path"]
    if path.endswith("/decision"):
        at = parse_qs(scope["query_string"].decode())["at"][0]
        body = {
            "timestamp": at,
            "valid_until": (datetime.fromisoformat(at) + STEP).isoformat(),
            "supply_airflow_m3s": airflow_for(datetime.fromisoformat(at)),
            "setpoint_c": 24.0,
            "source": "policy",
            "reason": "trivial",
        }
    else:
        body = {"inserted": 1, "updated": 0, "unchanged": 0, "training_run": None}
    data = json.dumps(body).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(data)).encode())]
    await send({"type": "http.response.start", "status": 200, "headers": headers})
    await send({"type": "http.response.body", "body": data})


def main() -> None:
    """Serve a well-behaved fake service until interrupted."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--port", type=int, default=8765)
    parser.add_argument("--token", default="gw-token")
    parser.add_argument("--building-id", default="b1")
    parser.add_argument("--uvicorn", action="store_true", help="serve trivial_asgi_app with uvicorn instead")
    args = parser.parse_args()
    if args.uvicorn:
        import uvicorn

        uvicorn.run(trivial_asgi_app, host="127.0.0.1", port=args.port, log_level="warning", access_log=False)
        return
    fake = FakeService(token=args.token, building_id=args.building_id)
    fake.server.server_close()
    fake.server = ThreadingHTTPServer(("127.0.0.1", args.port), fake.server.RequestHandlerClass)
    print(
        f"fake service on http://127.0.0.1:{args.port}  building {args.building_id}  token {args.token}",
        flush=True,
    )
    try:
        fake.server.serve_forever()
    except KeyboardInterrupt:
        pass


if __name__ == "__main__":
    main()
