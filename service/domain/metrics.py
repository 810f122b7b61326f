"""A small, thread-safe Prometheus metrics registry (text exposition format 0.0.4).

One :class:`Metrics` object is made per app (``app.state.metrics``, ``MetricsDep`` in
routes) and passed to whatever else counts things, so tests see their own numbers.
Written here rather than pulling in prometheus-client: counters and histograms with
labels are all the service needs.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Iterable, Sequence

LabelValues = tuple[str, ...]

DEFAULT_LATENCY_BUCKETS_S = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)


def _escape(value: str) -> str:
    return value.replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')


def _labels(names: Sequence[str], values: Sequence[str], extra: str = "") -> str:
    parts = [f'{n}="{_escape(v)}"' for n, v in zip(names, values, strict=True)]
    if extra:
        parts.append(extra)
    return "{" + ",".join(parts) + "}" if parts else ""


def _number(value: float) -> str:
    if math.isinf(value):
        return "+Inf" if value > 0 else "-Inf"
    return repr(float(value)) if not float(value).is_integer() else str(int(value))


class Counter:
    """A monotonically increasing count, per label values."""

    kind = "counter"

    def __init__(self, name: str, help_: str, labelnames: Sequence[str] = ()) -> None:
        self.name, self.help, self.labelnames = name, help_, tuple(labelnames)
        self._values: dict[LabelValues, float] = {}
        self._lock = threading.Lock()
        if not self.labelnames:
            self._values[()] = 0.0

    def inc(self, amount: float = 1.0, **labels: str) -> None:
        """Add ``amount`` (>= 0) to the count of these label values."""
        if amount < 0:
            raise ValueError(f"counter {self.name} cannot decrease (amount={amount})")
        key = self._key(labels)
        with self._lock:
            self._values[key] = self._values.get(key, 0.0) + amount

    def touch(self, **labels: str) -> None:
        """Make a label combination visible with value 0 before it is first counted."""
        key = self._key(labels)
        with self._lock:
            self._values.setdefault(key, 0.0)

    def value(self, **labels: str) -> float:
        """Return the current count of these label values (0 if never counted)."""
        with self._lock:
            return self._values.get(self._key(labels), 0.0)

    def _key(self, labels: dict[str, str]) -> LabelValues:
        if set(labels) != set(self.labelnames):
            raise ValueError(f"{self.name} takes labels {self.labelnames}, got {tuple(labels)}")
        return tuple(str(labels[n]) for n in self.labelnames)

    def samples(self) -> Iterable[str]:
        with self._lock:
            items = sorted(self._values.items())
        for key, value in items:
            yield f"{self.name}{_labels(self.labelnames, key)} {_number(value)}"


class Histogram:
    """Observations counted into cumulative buckets, per label values."""

    kind = "histogram"

    def __init__(
        self,
        name: str,
        help_: str,
        labelnames: Sequence[str] = (),
        buckets: Sequence[float] = DEFAULT_LATENCY_BUCKETS_S,
    ) -> None:
        self.name, self.help, self.labelnames = name, help_, tuple(labelnames)
        self.buckets = tuple(sorted(buckets)) + (math.inf,)
        self._series: dict[LabelValues, list[float]] = {}  # bucket counts..., sum, count
        self._lock = threading.Lock()

    def observe(self, value: float, **labels: str) -> None:
        """Record one observation."""
        if set(labels) != set(self.labelnames):
            raise ValueError(f"{self.name} takes labels {self.labelnames}, got {tuple(labels)}")
        key = tuple(str(labels[n]) for n in self.labelnames)
        with self._lock:
            series = self._series.get(key)
            if series is None:
                series = self._series[key] = [0.0] * (len(self.buckets) + 2)
            for i, bound in enumerate(self.buckets):
                if value <= bound:
                    series[i] += 1
                    break
            series[-2] += value
            series[-1] += 1

    def count(self, **labels: str) -> float:
        """Return how many observations these label values have."""
        key = tuple(str(labels[n]) for n in self.labelnames)
        with self._lock:
            series = self._series.get(key)
            return series[-1] if series else 0.0

    def samples(self) -> Iterable[str]:
        with self._lock:
            items = sorted((k, list(v)) for k, v in self._series.items())
        for key, series in items:
            cumulative = 0.0
            for bound, n in zip(self.buckets, series, strict=False):
                cumulative += n
                le = f'le="{_number(bound)}"'
                yield f"{self.name}_bucket{_labels(self.labelnames, key, le)} {_number(cumulative)}"
            yield f"{self.name}_sum{_labels(self.labelnames, key)} {_number(series[-2])}"
            yield f"{self.name}_count{_labels(self.labelnames, key)} {_number(series[-1])}"


class Registry:
    """A named set of metrics, rendered together."""

    def __init__(self) -> None:
        self._metrics: dict[str, Counter | Histogram] = {}
        self._lock = threading.Lock()

    def counter(self, name: str, help_: str, labelnames: Sequence[str] = ()) -> Counter:
        """Register (or return the already registered) counter ``name``."""
        return self._register(Counter(name, help_, labelnames))  # type: ignore[return-value]

    def histogram(
        self,
        name: str,
        help_: str,
        labelnames: Sequence[str] = (),
        buckets: Sequence[float] = DEFAULT_LATENCY_BUCKETS_S,
    ) -> Histogram:
        """Register (or return the already registered) histogram ``name``."""
        return self._register(Histogram(name, help_, labelnames, buckets))  # type: ignore[return-value]

    def _register(self, metric: Counter | Histogram) -> Counter | Histogram:
        with self._lock:
            old = self._metrics.get(metric.name)
            if old is not None:
                if type(old) is not type(metric) or old.labelnames != metric.labelnames:
                    raise ValueError(f"metric {metric.name} already registered with another type or labels")
                return old
            self._metrics[metric.name] = metric
            return metric

    def render(self) -> str:
        """Return every metric in the Prometheus text format."""
        with self._lock:
            metrics = list(self._metrics.values())
        lines: list[str] = []
        for metric in metrics:
            lines.append(f"# HELP {metric.name} {metric.help}")
            lines.append(f"# TYPE {metric.name} {metric.kind}")
            lines.extend(metric.samples())
        return "\n".join(lines) + "\n"


DECISION_SOURCES = ("policy", "fallback")


class Metrics:
    """The service's metrics; later issues add theirs with ``metrics.registry.counter(...)``."""

    def __init__(self) -> None:
        self.registry = Registry()
        self.http_requests = self.registry.counter(
            "modnn_http_requests_total",
            "HTTP requests by method, route template and status.",
            ("method", "route", "status"),
        )
        self.http_latency = self.registry.histogram(
            "modnn_http_request_duration_seconds",
            "HTTP request latency by method and route template.",
            ("method", "route"),
        )
        self.readings_ingested = self.registry.counter(
            "modnn_readings_ingested_total",
            "Readings received, by outcome (inserted, updated, unchanged).",
            ("result",),
        )
        self.forecast_points_ingested = self.registry.counter(
            "modnn_forecast_points_ingested_total", "Forecast points received, by outcome.", ("result",)
        )
        self.decisions = self.registry.counter(
            "modnn_decisions_total", "Decisions served, by source (policy or fallback).", ("source",)
        )
        for result in ("inserted", "updated", "unchanged"):
            self.readings_ingested.touch(result=result)
            self.forecast_points_ingested.touch(result=result)
        for source in DECISION_SOURCES:
            self.decisions.touch(source=source)

    def render(self) -> str:
        """Return the exposition text."""
        return self.registry.render()
