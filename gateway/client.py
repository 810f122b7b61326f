"""The HTTP client of the service's gateway endpoints: one building, one keep-alive connection.

Shared by `modnn-gateway` (gateway.runner) and the testbed's service controller
(simulator_bridge.service_client). Standard library and httpx only, so a BMS host runs the
gateway without the service, EnergyPlus or torch.
"""

from __future__ import annotations

import http.client
import json
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from datetime import datetime
from typing import Any
from urllib.parse import quote, urlsplit

import httpx


class ServiceError(Exception):
    """A call to the service failed; `kind` is a short tag counted in kpis.json."""

    def __init__(self, kind: str, message: str, status: int | None = None) -> None:
        super().__init__(message)
        self.kind = kind
        self.status = status


class _KeepAlive:
    """One keep-alive HTTP/1.1 connection (the standard library's http.client), opened on first use.

    A request on a reused connection that the server has closed meanwhile (an idle keep-alive
    timeout, a restart) is sent once more on a new connection: every request of the client is
    idempotent (readings and forecasts are upserts, the rest are reads). Any other failure closes the
    connection and is raised; the next request opens a new one.
    """

    def __init__(self, base_url: str, timeout_s: float) -> None:
        parts = urlsplit(base_url)
        # A URL that cannot work fails every request as a connection failure (as httpx's did), so the
        # bridge's local baseline and spool take over and the run's summary names the URL.
        self._invalid = None if parts.scheme in ("http", "https") and parts.hostname else (
            f"service URL must be http(s)://host[:port][/path], got {base_url!r}")
        self._cls = http.client.HTTPSConnection if parts.scheme == "https" else http.client.HTTPConnection
        self._host, self._port, self._timeout = parts.hostname, parts.port, timeout_s
        self.prefix = parts.path.rstrip("/")
        self._conn: http.client.HTTPConnection | None = None

    def request(self, method: str, target: str, headers: dict[str, str], body: bytes | None) -> tuple[int, bytes]:
        if self._invalid:
            raise ConnectionError(self._invalid)
        for _ in range(2):
            fresh = self._conn is None
            if self._conn is None:
                self._conn = self._cls(self._host, self._port, timeout=self._timeout)
            try:
                self._conn.request(method, target, body=body, headers=headers)
                response = self._conn.getresponse()
                data = response.read()
                if response.will_close:
                    self.close()
                return response.status, data
            except (http.client.RemoteDisconnected, BrokenPipeError, ConnectionResetError):
                self.close()
                if fresh:
                    raise
            except BaseException:
                self.close()
                raise
        raise AssertionError("unreachable")

    def close(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None


class ServiceClient:
    """One building's gateway endpoints over one keep-alive connection.

    By default the requests go through the standard library's http.client (``_KeepAlive``) with
    prebuilt targets and headers, a fraction of the CPU of httpx's client, URL parsing and h11 on
    every request of an interval (docs/benchmarks.md). With a
    ``transport`` (the tests' ``httpx.MockTransport``) requests go to it as httpx requests instead.
    """

    def __init__(
        self,
        base_url: str,
        building_id: str,
        token: str,
        *,
        timeout_s: float = 2.0,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        self.building_id = str(building_id)
        self._base = f"{base_url.rstrip('/')}/v1/buildings/{quote(str(building_id), safe='')}"
        self._transport = transport  # None: the http.client connection below
        self._conn = None if transport is not None else _KeepAlive(base_url, timeout_s)
        self._target = "" if self._conn is None else f"{self._conn.prefix}/v1/buildings/{quote(str(building_id), safe='')}"
        self._auth = f"Bearer {token}"
        self._timeout = httpx.Timeout(timeout_s).as_dict()

    def _send(self, method: str, path: str, content: bytes | None, headers: dict[str, str]) -> tuple[int, bytes]:
        """(status, body) of one request, or ServiceError("timeout" | "connect" | "bad_response")."""
        what = f"{method} {path.partition('?')[0]}"
        if self._conn is not None:
            try:
                return self._conn.request(method, self._target + path, headers, content)
            except TimeoutError as exc:
                raise ServiceError("timeout", f"{what}: timed out ({type(exc).__name__})") from exc
            except http.client.RemoteDisconnected as exc:  # before HTTPException: it is both
                raise ServiceError("connect", f"{what}: {type(exc).__name__}: {exc}") from exc
            except http.client.HTTPException as exc:  # a malformed answer: still the service's fault
                raise ServiceError("bad_response", f"{what}: {type(exc).__name__}: {exc}") from exc
            except OSError as exc:
                raise ServiceError("connect", f"{what}: {type(exc).__name__}: {exc}") from exc
        assert self._transport is not None
        request = httpx.Request(method, httpx.URL(self._base + path), headers=headers, content=content or b"",
                                extensions={"timeout": self._timeout})
        try:
            response = self._transport.handle_request(request)
            try:
                response.read()
            finally:
                response.close()
        except httpx.TimeoutException as exc:
            raise ServiceError("timeout", f"{what}: timed out ({type(exc).__name__})") from exc
        except httpx.TransportError as exc:
            raise ServiceError("connect", f"{what}: {type(exc).__name__}: {exc}") from exc
        except httpx.HTTPError as exc:  # e.g. a body that cannot be decoded: still the service's fault
            raise ServiceError("bad_response", f"{what}: {type(exc).__name__}: {exc}") from exc
        return response.status_code, response.content

    def _request(self, method: str, path: str, body: Any = None) -> dict[str, Any]:
        headers = {"Authorization": self._auth, "Accept": "application/json"}
        content = None
        if body is not None:
            headers["Content-Type"] = "application/json"
            content = json.dumps(body, separators=(",", ":"), allow_nan=False).encode()
        status, data = self._send(method, path, content, headers)
        what = f"{method} {path.partition('?')[0]}"
        if status >= 400:
            text = data[:300].decode("utf-8", errors="replace")
            raise ServiceError(f"http_{status}", f"{what}: HTTP {status}: {text}", status=status)
        try:
            parsed = json.loads(data)
        except ValueError as exc:
            raise ServiceError("bad_response", f"{what}: response is not JSON") from exc
        if not isinstance(parsed, dict):
            raise ServiceError("bad_response", f"{what}: response is not a JSON object")
        return parsed

    def post_readings(self, readings: list[dict[str, Any]]) -> dict[str, Any]:
        """POST a batch of readings; return the response body."""
        return self._request("POST", "/readings", {"readings": readings})

    def post_forecast(self, issued_at: datetime, points: list[dict[str, Any]]) -> dict[str, Any]:
        """POST a weather forecast; return the response body."""
        return self._request("POST", "/forecasts", {"issued_at": issued_at.isoformat(), "points": points})

    def get_decision(self, at: datetime) -> dict[str, Any]:
        """GET the decision for the interval starting at `at` (ISO 8601 with offset, URL-encoded)."""
        return self._request("GET", f"/decision?at={quote(at.isoformat(), safe='')}")

    def post_decision(self, at: datetime, readings: list[dict[str, Any]]) -> dict[str, Any]:
        """POST the readings and ask for the decision for the interval starting at `at`, in ONE request
        (``POST .../decision``: the readings stored as by post_readings, then the decision as by
        get_decision); return the decision's body, with the readings' ``readings`` counts and
        ``training_run``. Refused readings (4xx) are refused as by post_readings, and no decision is made."""
        return self._request("POST", "/decision", {"at": at.isoformat(), "readings": readings})

    def get_training_run(self, run_id: Any) -> dict[str, Any]:
        """GET one training run (for the training wait hook)."""
        return self._request("GET", f"/training-runs/{quote(str(run_id), safe='')}")

    def close(self) -> None:
        """Close the connection."""
        if self._conn is not None:
            self._conn.close()
        if self._transport is not None:
            self._transport.close()


# After a training run the simulation waited for (wait_for_training): how often and how long a
# decision answering model_loading is asked again (a load takes well under a second; past the bound
# the fallback applies).
CHAMPION_POLL_S = 0.05
CHAMPION_WAIT_MAX_S = 60.0


def decision_once_loaded(client: ServiceClient, at: datetime, body: dict[str, Any], *,
                         sleep: Callable[[float], None] = time.sleep,
                         clock: Callable[[], float] = time.monotonic) -> tuple[dict[str, Any], int]:
    """``body``, the decision for ``at``, or while it answers ``model_loading`` (the service loads a
    promoted version in the background) the decision asked again, for at most CHAMPION_WAIT_MAX_S;
    and how many times it was asked again. A simulated building that paused for a training run
    resumes on the run's champion, so its result does not depend on how fast a model loads."""
    t0, again = clock(), 0
    while str(body.get("reason") or "").startswith("model_loading") and clock() - t0 < CHAMPION_WAIT_MAX_S:
        again += 1
        sleep(CHAMPION_POLL_S)
        body = client.get_decision(at)
    return body, again


@dataclass(frozen=True)
class Backoff:
    """Waits between the final flush's attempts: initial_s, doubling, at most max_delay_s, total_s in all."""

    total_s: float = 60.0  # give up once this long has passed since the first attempt (0: one attempt)
    initial_s: float = 0.25  # wait after the first failed attempt
    factor: float = 2.0  # each wait is this many times the previous one
    max_delay_s: float = 10.0  # the longest wait between two attempts

    def delays(self) -> Iterator[float]:
        """Yield the successive waits before the budget is considered (unbounded; the caller cuts it)."""
        delay = self.initial_s
        while True:
            yield delay
            delay = min(self.max_delay_s, delay * self.factor)
