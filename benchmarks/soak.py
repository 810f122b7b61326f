"""Soak: many gateways posting readings and asking for decisions against a real ``modnn serve`` on loopback.

    python -m benchmarks.soak                         # 10 minutes, 20 gateways, every 0.5 s (make soak)
    python -m benchmarks.soak --duration 60 --json out/soak.json
    python -m benchmarks.soak --database-url postgresql+psycopg://postgres@127.0.0.1:5432/DB

Each gateway is a thread with its own keep-alive connection and its own building. Every
``--interval`` seconds (phases spread evenly over the gateways, at a fixed rate: a late step
is not made up for by a burst) it posts the reading of the next 15-minute interval and asks
for the decision of the interval that starts there, like the bridge does; every 4th step it
also posts a 24-hour weather forecast. Simulated time advances 15 minutes per step from 40
days ago, so a 10-minute soak crosses about 12 local days (the per-day caches roll over).
The buildings have no champion: this measures the ingestion and fallback decision path that
every step takes; the control law's cost is in benchmarks/decision_bench.py.

Recorded: every request's latency and status, and the server process's resident memory
(VmRSS, sampled every second). The "start" window is the first ``--window`` fraction of the
measured time (after ``--warmup`` seconds that are not measured), the "end" window the last
one; latency percentiles and mean RSS are compared between them. Bounded by ``--duration``
and ``--max-requests``. Traffic only to 127.0.0.1. Linux (reads /proc).
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import threading
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import httpx

from service.procs import ServeProcess, ServiceProcessError, log_tail, service_env

ADMIN_TOKEN = "soak-admin-token-0123456789abcdef"
STEP = timedelta(minutes=15)


def rss_mb(pid: int) -> float:
    """Return the resident set size of a process in MiB (Linux /proc)."""
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    raise RuntimeError(f"no VmRSS for pid {pid}")


def serve_process(database_url: str, log_path: Path) -> ServeProcess:
    """The soaked ``modnn serve`` (not started): access log off, as in production; ready on /readyz."""
    env = service_env(
        database_url,
        ADMIN_TOKEN,
        MODNN_SCHEDULER_IN_PROCESS="false",  # no training in the middle of a memory measurement
        MODNN_FIRST_TRAINING_DAYS="3650",
    )
    return ServeProcess(env, log_path, ready_path="/readyz", timeout_s=90.0, stop_timeout_s=15.0)


@dataclass
class Sample:
    t: float  # seconds since the measured start
    kind: str  # "readings" | "decision" | "forecast"
    status: int  # HTTP status, 0 for a transport error
    latency_ms: float


@dataclass
class Shared:
    stop: threading.Event = field(default_factory=threading.Event)
    samples: list[Sample] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)
    requests: int = 0


def _reading(ts: datetime, k: int) -> dict[str, Any]:
    return {
        "timestamp": ts.isoformat(),
        "zone_temp_c": 23.0 + (k % 30) / 10,
        "outdoor_temp_c": 20.0 + (k % 60) / 4,
        "solar_w_m2": float((k * 37) % 900),
        "occupancy": float(k % 2),
        "hvac_power_w": -1500.0 if k % 3 else 0.0,
        "supply_airflow_m3s": 0.12 if k % 3 else 0.0,
    }


def _forecast(ts: datetime) -> dict[str, Any]:
    points = [{"timestamp": (ts + STEP * (i + 1)).isoformat(), "outdoor_temp_c": 25.0 + i % 10, "solar_w_m2": 100.0}
              for i in range(96)]
    return {"issued_at": ts.isoformat(), "points": points}


def _gateway(base: str, building_id: str, token: str, *, phase_s: float, interval_s: float, sim_start: datetime,
             t0: float, warmup_s: float, shared: Shared, max_requests: int) -> None:
    headers = {"Authorization": f"Bearer {token}"}
    with httpx.Client(base_url=base, headers=headers, timeout=10.0) as http:
        k = 0
        while not shared.stop.is_set():
            due = t0 + phase_s + k * interval_s
            delay = due - time.monotonic()
            if delay > 0:
                if shared.stop.wait(delay):
                    break
            ts = sim_start + STEP * (k + 1)
            calls: list[tuple[str, str, str, Any]] = [
                ("readings", "POST", f"/v1/buildings/{building_id}/readings", {"readings": [_reading(ts, k)]}),
                ("decision", "GET", f"/v1/buildings/{building_id}/decision?at={ts.isoformat().replace('+', '%2B')}", None),
            ]
            if k % 4 == 0:
                calls.insert(1, ("forecast", "POST", f"/v1/buildings/{building_id}/forecasts", _forecast(ts)))
            for kind, method, url, body in calls:
                started = time.monotonic()
                try:
                    status = http.request(method, url, json=body).status_code
                except httpx.HTTPError:
                    status = 0
                now = time.monotonic()
                with shared.lock:
                    shared.requests += 1
                    if started - t0 >= warmup_s:
                        shared.samples.append(Sample(started - t0 - warmup_s, kind, status, (now - started) * 1e3))
                    if shared.requests >= max_requests:
                        shared.stop.set()
            k += 1


def _percentiles(values: list[float]) -> dict[str, float]:
    if not values:
        return {"n": 0}
    v = sorted(values)

    def p(q: float) -> float:
        return round(v[min(len(v) - 1, int(q * len(v)))], 2)

    return {"n": len(v), "p50_ms": p(0.5), "p95_ms": p(0.95), "p99_ms": p(0.99), "max_ms": round(v[-1], 2),
            "mean_ms": round(statistics.fmean(v), 2)}


def run(*, duration_s: float = 600.0, gateways: int = 20, interval_s: float = 0.5, warmup_s: float = 10.0,
        window: float = 0.2, max_requests: int = 1_000_000, database_url: str | None = None,
        work_dir: Path | None = None) -> dict[str, Any]:
    """Run one soak; return its measurements (JSON-ready)."""
    tmp = tempfile.TemporaryDirectory(prefix="modnn-soak-") if work_dir is None else None
    work = Path(tmp.name) if tmp is not None else work_dir
    assert work is not None
    work.mkdir(parents=True, exist_ok=True)
    url = database_url or f"sqlite:///{work / 'soak.db'}"
    server = serve_process(url, work / "serve.log")
    shared = Shared()
    rss: list[tuple[float, float]] = []
    try:
        server.start()
        assert server.proc is not None
        admin = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
        buildings = []
        with httpx.Client(base_url=server.base, timeout=10.0) as http:
            for g in range(gateways):
                made = http.post("/v1/buildings", json={"name": f"soak {g}", "timezone": "Etc/GMT+7"}, headers=admin)
                made.raise_for_status()
                buildings.append((made.json()["id"], made.json()["gateway_token"]))
        now = datetime.now(UTC).replace(second=0, microsecond=0)
        sim_start = now - timedelta(days=40, minutes=now.minute % 15)
        t0 = time.monotonic()
        threads = [
            threading.Thread(
                target=_gateway, daemon=True, name=f"gateway-{g}",
                args=(server.base, bid, token),
                kwargs={"phase_s": g * interval_s / gateways, "interval_s": interval_s, "sim_start": sim_start,
                        "t0": t0, "warmup_s": warmup_s, "shared": shared, "max_requests": max_requests},
            )
            for g, (bid, token) in enumerate(buildings)
        ]
        for th in threads:
            th.start()
        end = t0 + warmup_s + duration_s
        while time.monotonic() < end and not shared.stop.is_set():
            if server.proc.poll() is not None:
                raise ServiceProcessError(f"modnn serve died (exit {server.proc.returncode})", server.log_path,
                                          log_tail(server.log_path, 2000))
            elapsed = time.monotonic() - t0 - warmup_s
            if elapsed >= 0:
                rss.append((elapsed, rss_mb(server.proc.pid)))
            shared.stop.wait(1.0)
        measured_s = max(1e-9, min(duration_s, time.monotonic() - t0 - warmup_s))
        shared.stop.set()
        for th in threads:
            th.join(15)
        server_log = log_tail(server.log_path)
    finally:
        server.stop()
        if tmp is not None:
            tmp.cleanup()

    samples = shared.samples
    span = window * measured_s
    first = [s for s in samples if s.t < span]
    last = [s for s in samples if s.t >= measured_s - span]
    statuses: dict[str, int] = {}
    for s in samples:
        statuses[str(s.status)] = statuses.get(str(s.status), 0) + 1
    rss_first = [m for t, m in rss if t < span]
    rss_last = [m for t, m in rss if t >= measured_s - span]

    def by_kind(group: list[Sample]) -> dict[str, Any]:
        out = {"all": _percentiles([s.latency_ms for s in group])}
        for kind in ("readings", "decision", "forecast"):
            out[kind] = _percentiles([s.latency_ms for s in group if s.kind == kind])
        return out

    rss_start = statistics.fmean(rss_first) if rss_first else float("nan")
    rss_end = statistics.fmean(rss_last) if rss_last else float("nan")
    # The second half alone: the warm-up growth (allocator arenas, caches filling) is over by then.
    rss_mid = [m for t, m in rss if abs(t - measured_s / 2) <= span / 2]
    rss_half = rss_end - statistics.fmean(rss_mid) if rss_mid else float("nan")
    return {
        "config": {"duration_s": duration_s, "gateways": gateways, "interval_s": interval_s, "warmup_s": warmup_s,
                   "window": window, "max_requests": max_requests,
                   "backend": "sqlite" if url.startswith("sqlite") else "postgres"},
        "measured_s": round(measured_s, 1),
        "requests": len(samples),
        "requests_per_s": round(len(samples) / measured_s, 1),
        "statuses": statuses,
        "errors": sum(n for st, n in statuses.items() if not st.startswith("2")),
        "latency_start": by_kind(first),
        "latency_end": by_kind(last),
        "rss_mb": {"start": round(rss_start, 1), "end": round(rss_end, 1), "max": round(max(m for _, m in rss), 1),
                   "growth": round(rss_end - rss_start, 1), "growth_second_half": round(rss_half, 1),
                   "series": [(round(t, 1), round(m, 1)) for t, m in rss[:: max(1, len(rss) // 60)]]},
        "server_log_tracebacks": server_log.count("Traceback"),
    }


def markdown(result: dict[str, Any]) -> str:
    """Return the result as a markdown table (start window vs end window)."""
    s, e, r = result["latency_start"], result["latency_end"], result["rss_mb"]
    rows = [
        "| measure | start window | end window |",
        "| --- | --- | --- |",
        f"| server RSS, MiB (mean) | {r['start']} | {r['end']} |",
    ]
    for kind in ("readings", "decision", "forecast", "all"):
        a, b = s[kind], e[kind]
        if a.get("n"):
            rows.append(f"| {kind} latency p50 / p95 / p99, ms | {a['p50_ms']} / {a['p95_ms']} / {a['p99_ms']} "
                        f"| {b['p50_ms']} / {b['p95_ms']} / {b['p99_ms']} |")
    c = result["config"]
    head = (f"{c['gateways']} gateways every {c['interval_s']} s for {result['measured_s']} s ({c['backend']}): "
            f"{result['requests']} requests, {result['requests_per_s']}/s, statuses {result['statuses']}, "
            f"RSS max {r['max']} MiB, growth {r['growth']} MiB ({r['growth_second_half']} MiB in the second half)")
    return head + "\n\n" + "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.soak", description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=600.0, help="measured seconds (default 600)")
    parser.add_argument("--gateways", type=int, default=20, help="concurrent gateways (default 20)")
    parser.add_argument("--interval", type=float, default=0.5, help="seconds between a gateway's steps (default 0.5)")
    parser.add_argument("--warmup", type=float, default=10.0, help="unmeasured seconds first (default 10)")
    parser.add_argument("--window", type=float, default=0.2, help="start/end window fraction (default 0.2)")
    parser.add_argument("--max-requests", type=int, default=1_000_000, help="stop after this many requests")
    parser.add_argument("--database-url", help="database (default: a temporary SQLite file)")
    parser.add_argument("--json", type=Path, help="also write the result here")
    args = parser.parse_args(argv)
    result = run(duration_s=args.duration, gateways=args.gateways, interval_s=args.interval, warmup_s=args.warmup,
                 window=args.window, max_requests=args.max_requests, database_url=args.database_url)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2))
    print(markdown(result))
    return 0 if result["errors"] == 0 and result["server_log_tracebacks"] == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
