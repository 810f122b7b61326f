"""Pure ASGI middleware (no BaseHTTPMiddleware: it costs a task and a copy per request)."""

from __future__ import annotations

import hashlib
import math
import re
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from typing import Any

from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.api.errors import error_response
from service.domain.metrics import Metrics


class BodySizeLimitMiddleware:
    """Answer 413 for a request body over ``max_body_bytes`` (by Content-Length, or as it streams in)."""

    def __init__(self, app: ASGIApp, max_body_bytes: int) -> None:
        self.app = app
        self.max_body_bytes = max_body_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = self.max_body_bytes
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    declared = 0
                if declared > limit:
                    response = error_response(
                        413,
                        "payload_too_large",
                        f"request body of {declared} bytes exceeds {limit} (MODNN_MAX_BODY_BYTES)",
                    )
                    await response(scope, receive, send)
                    return
                break
        received = 0

        async def limited_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    # FastAPI re-raises HTTPExceptions from reading the body; errors.py renders it.
                    raise StarletteHTTPException(
                        413, f"request body exceeds {limit} bytes (MODNN_MAX_BODY_BYTES)"
                    )
            return message

        await self.app(scope, limited_receive, send)


class RequestMetricsMiddleware:
    """Count requests and time them per method and route template (``/v1/buildings/{building_id}``)."""

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = 500
        sent: float | None = None  # when the last byte of the answer was handed over

        async def send_wrapper(message: Message) -> None:
            nonlocal status, sent
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)
            if message["type"] == "http.response.body" and not message.get("more_body", False):
                sent = time.perf_counter()

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            route: Any = scope.get("route")
            # Unmatched paths share one label so scanners cannot blow up the series count.
            template = getattr(route, "path", None) or "unmatched"
            method = scope.get("method", "")
            self.metrics.http_requests.inc(method=method, route=template, status=str(status))
            # The answer's latency: to its last byte, not counting background tasks run after it.
            end = sent if sent is not None else time.perf_counter()
            self.metrics.http_latency.observe(end - start, method=method, route=template)


# The ingestion endpoints the rate limit applies to (POST only; POST .../decision carries readings).
INGESTION_PATH = re.compile(r"^/v1/buildings/[^/]+/(readings|forecasts|decision)/?$")


class TokenBucketLimiter:
    """Token buckets per key: ``rate_per_s`` tokens a second, at most ``burst`` held.

    In-process and per replica (N replicas allow N times the rate). At most ``max_keys``
    buckets are kept (least recently used dropped), so a flood of random tokens cannot grow
    memory without bound; a dropped bucket comes back full, which only errs on the generous side.
    """

    def __init__(
        self,
        *,
        rate_per_s: float,
        burst: int,
        max_keys: int = 10_000,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if rate_per_s <= 0 or burst <= 0:
            raise ValueError(f"rate_per_s and burst must be positive, got {rate_per_s} and {burst}")
        self.rate_per_s = rate_per_s
        self.burst = float(burst)
        self.max_keys = max_keys
        self._clock = clock
        self._buckets: OrderedDict[str, tuple[float, float]] = OrderedDict()  # key -> (tokens, at)
        self._lock = threading.Lock()

    def acquire(self, key: str) -> float:
        """Take one token for ``key``; return 0.0 if granted, else the seconds until one is due."""
        now = self._clock()
        with self._lock:
            tokens, at = self._buckets.pop(key, (self.burst, now))
            tokens = min(self.burst, tokens + (now - at) * self.rate_per_s)
            wait = 0.0
            if tokens >= 1.0:
                tokens -= 1.0
            else:
                wait = (1.0 - tokens) / self.rate_per_s
            self._buckets[key] = (tokens, now)
            while len(self._buckets) > self.max_keys:
                self._buckets.popitem(last=False)
        return wait


class RateLimitMiddleware:
    """Answer 429 (with ``Retry-After``) when a bearer token posts to ingestion faster than its bucket allows.

    It runs before authentication and before the body is read, so a limited request costs
    neither a database round trip nor JSON parsing. Requests without a bearer token pass
    (authentication answers 401). The bucket key is a hash of the token, so raw tokens are
    not kept in memory beyond the request.
    """

    def __init__(self, app: ASGIApp, limiter: TokenBucketLimiter) -> None:
        self.app = app
        self.limiter = limiter

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope.get("method") != "POST" or not INGESTION_PATH.match(scope.get("path", "")):
            await self.app(scope, receive, send)
            return
        token = b""
        for name, value in scope.get("headers", ()):
            if name == b"authorization":
                scheme, _, token = value.partition(b" ")
                if scheme.lower() != b"bearer":
                    token = b""
                break
        token = token.strip()
        if not token:
            await self.app(scope, receive, send)
            return
        wait = self.limiter.acquire(hashlib.sha256(token).hexdigest())
        if wait <= 0.0:
            await self.app(scope, receive, send)
            return
        retry_after = max(1, math.ceil(wait))
        response = error_response(
            429,
            "too_many_requests",
            f"rate limit of {self.limiter.rate_per_s:g} ingestion requests/s per token "
            f"(burst {self.limiter.burst:g}) exceeded; nothing was written, retry after {retry_after} s "
            "(MODNN_RATE_LIMIT_PER_S, MODNN_RATE_LIMIT_BURST)",
            headers={"Retry-After": str(retry_after)},
        )
        await response(scope, receive, send)
