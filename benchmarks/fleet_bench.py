"""Fleet benchmark: N simulated houses through two API replicas and two training workers on one Postgres.

    python -m benchmarks.fleet_bench                 # 20 houses, 6 days each, 4 at a time
    python -m benchmarks.fleet_bench --quick         # 4 houses, 5 days (development)
    python -m benchmarks.fleet_bench --houses 8 --concurrency 2 --json out/fleet.json

The deployment (set-up, not timed): a throw-away Postgres database, migrated once; two
``modnn serve`` processes (the API replicas, no scheduler inside) and two ``modnn scheduler``
processes (triggers and a training worker each). Each house is a building created through the
admin API with the time zone of its climate, then driven by the EnergyPlus bridge
(``simulator_bridge``, the service controller with ``--wait-for-training``) as a process of its
own; houses alternate between the two replicas and differ in seed and climate (Denver, Phoenix,
Miami, Chicago in turn). At most ``--concurrency`` houses run at a time, so the two cores are not
swamped by EnergyPlus.

Training: the data trigger queues a house's first run once 4 days of readings are in (the
fewest the time split takes: 3 days train/validation/test, and a 1.5-day training window), then
one a day; small budgets (3 ModNN epochs, 3 control-law epochs, default model sizes, so the
decision cost is the production one) and an open gate (this measures serving and the run queue,
not model quality). The simulated house waits while its run is queued or running, as in the demo.

Measured: every decision request of every bridge (``POST /decision`` with the interval's reading,
so its time includes the reading's write; ``GET /decision`` after a refused reading), timed around the HTTP request inside the
bridge's transport (loopback, keep-alive): decisions per second over the fleet's wall time,
latency p50/p99 and the slowest, decisions by source and fallback reason (and the steps the
bridge's own baseline decided because the service did not answer in time); training runs per
building, whether any two of a building's runs overlapped (a poller reads ``training_runs`` every
0.25 s and the finished runs' intervals are compared), queue wait and run duration; wall time.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from datetime import date, timedelta
from pathlib import Path
from typing import Any

import httpx

from benchmarks.ingest_bench import (
    ADMIN_TOKEN,
    DEFAULT_POSTGRES_URL,
    Server,
    _drop_postgres_database,
    _postgres_database,
)
from service.procs import REPO, service_env

ADMIN = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
CLIMATES = ("usa_co_denver", "usa_az_phoenix", "usa_fl_miami", "usa_il_chicago")
TOKEN_ENV = "FLEET_GATEWAY_TOKEN"  # the house process reads its gateway token here, never from argv


def deployment_env(first_training_days: int, retrain_every_days: int) -> dict[str, str]:
    """The MODNN_* settings of the replicas and the workers."""
    return {
        "MODNN_SCHEDULER_IN_PROCESS": "false",
        "MODNN_FIRST_TRAINING_DAYS": str(first_training_days),
        "MODNN_RETRAIN_EVERY_DAYS": str(retrain_every_days),
        "MODNN_RETRAIN_CRON": "off",  # simulated time: the data trigger only
        "MODNN_TRAINING_KINDS": "modnn",
        "MODNN_TRAINING_MAX_EPOCHS": "3",
        "MODNN_POLICY_MAX_EPOCHS": "3",
        "MODNN_GATE_MMD_MAX": "10",
        "MODNN_GATE_MAE_MAX_C": "10",
        "MODNN_GATE_CHAMPION_MARGIN_C": "10",
        "MODNN_WORKER_POLL_S": "0.5",
        "MODNN_TRIGGER_POLL_S": "10",
        "MODNN_RATE_LIMIT_PER_S": "0",
    }


def _pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(q * (len(xs) - 1))))]


# --- one house (a process of its own) ------------------------------------------------------------------


def run_house(args: argparse.Namespace) -> int:
    """``fleet_bench house ...``: run one bridge against one replica; write the timed decisions as JSON."""
    from simulator_bridge.controllers import BaselineController
    from simulator_bridge.engine import SimulationConfig, run_simulation
    from simulator_bridge.service_client import ServiceClient, ServiceController
    from simulator_bridge.weather import read_epw, resolve_weather

    records: list[list[Any]] = []  # [ms, status, source, reason code, model_version]
    others: dict[str, list[float]] = {"readings": [], "forecasts": [], "training-runs": []}  # ms of other requests

    class TimedTransport(httpx.BaseTransport):
        """The bridge's keep-alive transport, timing each decision request (the body read included)."""

        def __init__(self) -> None:
            self.inner = httpx.HTTPTransport()

        def handle_request(self, request: httpx.Request) -> httpx.Response:
            if not request.url.path.endswith("/decision"):
                kind = next((k for k in others if f"/{k}" in request.url.path), None)
                t0 = time.perf_counter()
                response = self.inner.handle_request(request)
                if kind is not None:
                    response.read()
                    others[kind].append(round((time.perf_counter() - t0) * 1000, 3))
                return response
            t0 = time.perf_counter()
            try:
                response = self.inner.handle_request(request)
                response.read()
            except httpx.TimeoutException:
                records.append([(time.perf_counter() - t0) * 1000, None, "timeout", "timeout", None])
                raise
            except httpx.TransportError:
                records.append([(time.perf_counter() - t0) * 1000, None, "error", "connect", None])
                raise
            ms = (time.perf_counter() - t0) * 1000
            source, code, version = "error", f"http_{response.status_code}", None
            if response.status_code == 200:
                try:
                    body = json.loads(response.content)
                    source, version = body["source"], body.get("model_version")
                    code = "policy" if source == "policy" else str(body.get("reason", "")).split(":")[0]
                except (ValueError, KeyError, TypeError):
                    source, code = "error", "bad_response"
            records.append([round(ms, 3), response.status_code, source, code, version])
            return response

        def close(self) -> None:
            self.inner.close()

    token = os.environ[TOKEN_ENV]
    weather = read_epw(resolve_weather(args.weather))
    client = ServiceClient(args.service_url, args.building_id, token, timeout_s=args.timeout,
                           transport=TimedTransport())
    controller = ServiceController(client, weather=weather, baseline=BaselineController(0.5), wait_for_training=True,
                                   progress=lambda msg: None)
    config = SimulationConfig(start=args.start, end=args.end, seed=args.seed, weather=args.weather,
                              timeout_s=args.timeout, controller_instance=controller)
    t0 = time.monotonic()
    result = run_simulation(config)
    out = {
        "building_id": args.building_id,
        "weather": args.weather,
        "seed": args.seed,
        "wall_s": round(time.monotonic() - t0, 2),
        "eplus_wall_s": round(result.eplus_wall_time_s, 2),
        "steps": result.kpis["steps"],
        "controller_counts": result.controller_counts,
        "service": result.service_stats,
        "decisions": records,
        "other_requests_ms": others,
    }
    Path(args.result).write_text(json.dumps(out))
    return 0


# --- the fleet -----------------------------------------------------------------------------------------


class RunPoller(threading.Thread):
    """Reads training_runs every 0.25 s; remembers the most queued/running runs a building had at once."""

    def __init__(self, database_url: str) -> None:
        super().__init__(daemon=True)
        from sqlalchemy import create_engine

        self.engine = create_engine(database_url)
        self.stop_event = threading.Event()
        self.samples = 0
        self.max_active_per_building = 0
        self.max_running = 0  # runs executing at once over the whole fleet (at most the worker count)

    def run(self) -> None:
        from sqlalchemy import text

        with self.engine.connect() as conn:
            while not self.stop_event.is_set():
                rows = conn.execute(text(
                    "SELECT building_id, count(*), sum(CASE WHEN status = 'running' THEN 1 ELSE 0 END) "
                    "FROM training_runs WHERE status IN ('queued', 'running') GROUP BY building_id"
                )).all()
                conn.rollback()
                if rows:
                    self.max_active_per_building = max(self.max_active_per_building, max(int(r[1]) for r in rows))
                self.max_running = max(self.max_running, sum(int(r[2] or 0) for r in rows))
                self.samples += 1
                self.stop_event.wait(0.25)

    def stop(self) -> None:
        self.stop_event.set()
        self.join(10)
        self.engine.dispose()


def _create_house(http: httpx.Client, i: int, weather: str) -> dict[str, str]:
    from simulator_bridge.provision import etc_zone
    from simulator_bridge.weather import read_epw, resolve_weather

    tz = etc_zone(read_epw(resolve_weather(weather)).location.utc_offset_h)
    r = http.post("/v1/buildings", json={"name": f"fleet house {i:02d} ({weather})", "timezone": tz}, headers=ADMIN)
    r.raise_for_status()
    return {"id": r.json()["id"], "token": r.json()["gateway_token"], "timezone": tz}


def _run_summary(database_url: str) -> dict[str, Any]:
    """Training runs per building from the database: counts, statuses, overlaps, waits and durations."""
    from sqlalchemy import create_engine, text

    engine = create_engine(database_url)
    try:
        with engine.connect() as conn:
            runs = conn.execute(text(
                "SELECT building_id, status, attempt, created_at, started_at, finished_at FROM training_runs "
                "ORDER BY building_id, created_at"
            )).all()
            by_source = dict(conn.execute(text("SELECT source, count(*) FROM decisions GROUP BY source")).all())
            promoted = conn.execute(text("SELECT count(*) FROM model_versions WHERE status IN ('champion', 'retired')"
                                         )).scalar_one()
    finally:
        engine.dispose()
    per_building: dict[str, list[Any]] = {}
    for r in runs:
        per_building.setdefault(r.building_id, []).append(r)
    overlaps = 0
    for rs in per_building.values():
        done = [r for r in rs if r.started_at is not None and r.finished_at is not None]
        for a, b in zip(done, done[1:], strict=False):
            if b.started_at < a.finished_at:
                overlaps += 1
    waits = [(r.started_at - r.created_at).total_seconds() for r in runs if r.started_at is not None]
    durations = [(r.finished_at - r.started_at).total_seconds() for r in runs
                 if r.started_at is not None and r.finished_at is not None]
    counts = [len(rs) for rs in per_building.values()]
    return {
        "runs": len(runs),
        "by_status": dict(Counter(r.status for r in runs)),
        "retried": sum(1 for r in runs if r.attempt > 1),
        "per_building": {"min": min(counts, default=0), "max": max(counts, default=0),
                         "mean": round(statistics.mean(counts), 2) if counts else 0},
        "overlapping_pairs": overlaps,
        "queue_wait_s": {"p50": round(statistics.median(waits), 1), "max": round(max(waits), 1)} if waits else None,
        "duration_s": {"p50": round(statistics.median(durations), 1), "max": round(max(durations), 1),
                       "sum": round(sum(durations), 1)} if durations else None,
        "versions_promoted": int(promoted),
        "stored_decisions_by_source": {k: int(v) for k, v in by_source.items()},
    }


STORAGE_TABLES = ("readings", "decisions", "forecast_points", "model_versions", "training_runs")


def _storage_summary(database_url: str, *, buildings: int, days: int) -> dict[str, Any]:
    """Measured on-disk size of the fleet's tables (heap + indexes + TOAST), per row and per building-year.

    Per building-year: readings and decisions are one row per 15 minutes (35,040 a year); forecast
    points scale with what the gateway posts (the bridge: the next 24 h every hour, kept per issue),
    so their rows per building-day are measured and scaled to 365 days.
    """
    from sqlalchemy import create_engine, text

    engine = create_engine(database_url)
    out: dict[str, Any] = {}
    try:
        with engine.connect() as conn:
            for table in STORAGE_TABLES:
                rows = int(conn.execute(text(f"SELECT count(*) FROM {table}")).scalar_one())
                size = int(conn.execute(text(f"SELECT pg_total_relation_size('{table}')")).scalar_one())
                out[table] = {"rows": rows, "bytes": size, "bytes_per_row": round(size / rows, 1) if rows else None}
    finally:
        engine.dispose()
    year = 365 * 96
    per_year: dict[str, float] = {}
    for table in ("readings", "decisions"):
        if out[table]["bytes_per_row"]:
            per_year[table] = out[table]["bytes_per_row"] * year
    fp = out["forecast_points"]
    if fp["rows"] and buildings and days:
        rows_per_day = fp["rows"] / (buildings * days)
        per_year["forecast_points"] = fp["bytes_per_row"] * rows_per_day * 365
        out["forecast_points"]["rows_per_building_day"] = round(rows_per_day, 1)
    out["per_building_year_mib"] = {k: round(v / 2**20, 2) for k, v in per_year.items()}
    return out


def run_fleet(args: argparse.Namespace) -> dict[str, Any]:
    py = sys.executable
    env_extra = deployment_env(args.first_training_days, args.retrain_every_days)
    start = date(2017, 6, 1)
    end = start + timedelta(days=args.days - 1)
    with tempfile.TemporaryDirectory(prefix="fleet-") as tmp_name:
        tmp = Path(tmp_name)
        url, conninfo = _postgres_database(args.postgres_url)
        servers: list[Server] = []
        workers: list[subprocess.Popen[bytes]] = []
        poller: RunPoller | None = None
        try:
            child_env = service_env(url, ADMIN_TOKEN, **env_extra)
            # Migrated once before any replica starts (two replicas migrating one fresh database would race).
            subprocess.run([py, "-m", "service.cli", "migrate", "--database-url", url], cwd=REPO, check=True,
                           env=child_env, stdout=subprocess.DEVNULL)
            for i in range(args.workers):
                with open(tmp / f"worker-{i}.log", "wb") as log:
                    workers.append(subprocess.Popen([py, "-m", "service.cli", "scheduler", "--log-level", "warning"],
                                                    cwd=REPO, env=child_env, stdout=log, stderr=subprocess.STDOUT))
            servers = [Server(url, extra_env=env_extra) for _ in range(args.replicas)]
            print(f"fleet: {args.replicas} API replicas {[s.base for s in servers]}, {args.workers} workers, "
                  f"{args.houses} houses x {args.days} days ({start}..{end}), {args.concurrency} at a time",
                  flush=True)
            houses = []
            for i in range(args.houses):  # each house is created through the replica it will talk to
                weather = CLIMATES[i % len(CLIMATES)]
                server = servers[i % len(servers)]
                with httpx.Client(base_url=server.base, timeout=30) as http:
                    created = _create_house(http, i, weather)
                houses.append({"i": i, "weather": weather, "seed": i, "api": i % len(servers),
                               "service_url": server.base, **created})
            poller = RunPoller(url)
            poller.start()
            results: list[dict[str, Any]] = []
            failures: list[str] = []
            lock = threading.Lock()
            t0 = time.monotonic()

            def one(h: dict[str, Any]) -> None:
                result_path = tmp / f"house-{h['i']:02d}.json"
                env = dict(child_env)
                env[TOKEN_ENV] = h["token"]
                cmd = [py, "-m", "benchmarks.fleet_bench", "house", "--service-url", h["service_url"],
                       "--building-id", h["id"], "--weather", h["weather"], "--seed", str(h["seed"]),
                       "--start", start.isoformat(), "--end", end.isoformat(), "--timeout", str(args.timeout),
                       "--result", str(result_path)]
                started = time.monotonic()
                proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True)
                with lock:
                    if proc.returncode != 0:
                        failures.append(f"house {h['i']}: exit {proc.returncode}: {proc.stderr[-1500:]}")
                        print(f"  house {h['i']:02d} FAILED ({proc.returncode})", flush=True)
                        return
                    res = json.loads(result_path.read_text())
                    res.update(api=h["api"], house=h["i"], started_s=round(started - t0, 1),
                               finished_s=round(time.monotonic() - t0, 1))
                    results.append(res)
                    c = Counter(d[2] for d in res["decisions"])
                    print(f"  [{time.monotonic() - t0:6.1f} s] house {h['i']:02d} {h['weather']:<15} api {h['api']} "
                          f"done in {res['wall_s']:.1f} s: {dict(c)}; {len(results)}/{len(houses)} houses done",
                          flush=True)

            stop_progress = threading.Event()

            def progress() -> None:
                while not stop_progress.wait(15):
                    with lock:
                        done = len(results)
                    print(f"  [{time.monotonic() - t0:6.1f} s] {done}/{len(houses)} houses done; max active runs "
                          f"per building {poller.max_active_per_building}, max running {poller.max_running}",
                          flush=True)

            threading.Thread(target=progress, daemon=True).start()
            with concurrent.futures.ThreadPoolExecutor(args.concurrency) as pool:
                list(pool.map(one, houses))
            wall = time.monotonic() - t0
            stop_progress.set()
            poller.stop()
            runs = _run_summary(url)
            storage = _storage_summary(url, buildings=len(houses), days=args.days)
            worker_codes = []
            for w in workers:
                w.terminate()
                worker_codes.append(w.wait(60))
        finally:
            if poller is not None and poller.is_alive():
                poller.stop()
            for w in workers:
                if w.poll() is None:
                    w.kill()
                    w.wait()
            for s in servers:
                s.stop()
            _drop_postgres_database(url, conninfo)
        if failures:
            raise SystemExit("fleet run failed:\n" + "\n".join(failures))

    decisions = [d for r in results for d in r["decisions"]]
    answered = [d[0] for d in decisions if d[1] == 200]
    by_source = Counter(d[2] for d in decisions)
    by_reason = Counter(d[3] for d in decisions)
    bridge_counts: Counter[str] = Counter()
    for r in results:
        bridge_counts.update(r["controller_counts"])
    per_api = {}
    for api in range(args.replicas):
        lat = [d[0] for r in results if r["api"] == api for d in r["decisions"] if d[1] == 200]
        if lat:
            per_api[str(api)] = {"decisions": len(lat), "p50_ms": round(statistics.median(lat), 1),
                                 "p99_ms": round(_pct(lat, 0.99), 1)}
    other_ms: dict[str, Any] = {}
    for kind in ("readings", "forecasts"):
        lat = [x for r in results for x in r.get("other_requests_ms", {}).get(kind, [])]
        if lat:
            other_ms[kind] = {"requests": len(lat), "p50": round(statistics.median(lat), 1),
                              "p99": round(_pct(lat, 0.99), 1), "max": round(max(lat), 1)}
    slowest = max(((d[0], r["house"], d[2], d[3]) for r in results for d in r["decisions"]), default=None)
    load = os.getloadavg()
    summary = {
        "config": {"houses": args.houses, "days": args.days, "period": f"{start}..{end}", "replicas": args.replicas,
                   "workers": args.workers, "concurrency": args.concurrency, "climates": sorted({r["weather"] for r in results}),
                   "first_training_days": args.first_training_days, "retrain_every_days": args.retrain_every_days,
                   "bridge_timeout_s": args.timeout},
        "wall_s": round(wall, 1),
        "decisions": len(decisions),
        "decisions_per_s": round(len(decisions) / wall, 2),
        "decision_latency_ms": {
            "p50": round(statistics.median(answered), 1) if answered else None,
            "p99": round(_pct(answered, 0.99), 1) if answered else None,
            "max": round(max(answered), 1) if answered else None,
            "mean": round(statistics.mean(answered), 1) if answered else None,
        },
        "slowest_decision": {"ms": round(slowest[0], 1), "house": slowest[1], "source": slowest[2],
                             "reason": slowest[3]} if slowest else None,
        "decisions_by_source": dict(by_source),
        "decisions_by_reason": dict(by_reason),
        "steps_by_bridge_controller": dict(bridge_counts),
        "per_api": per_api,
        "other_requests_ms": other_ms,
        "training_runs": {**runs, "max_active_per_building_seen": poller.max_active_per_building if poller else None,
                          "max_running_at_once_seen": poller.max_running if poller else None,
                          "poller_samples": poller.samples if poller else 0},
        "house_wall_s": {"p50": round(statistics.median(r["wall_s"] for r in results), 1),
                         "max": round(max(r["wall_s"] for r in results), 1)},
        "storage": storage,
        "workers_exit_codes": worker_codes,
        "load_average_at_end": [round(x, 2) for x in load],
    }
    return summary


def print_summary(s: dict[str, Any]) -> None:
    lat, tr = s["decision_latency_ms"], s["training_runs"]
    print(f"\nFleet: {s['config']['houses']} houses x {s['config']['days']} days, {s['config']['replicas']} replicas, "
          f"{s['config']['workers']} workers, {s['config']['concurrency']} houses at a time; wall {s['wall_s']} s "
          f"(load average at the end {s['load_average_at_end']})")
    print("\n| figure | value |\n| --- | --- |")
    print(f"| decisions | {s['decisions']} ({s['decisions_per_s']}/s over the wall time) |")
    print(f"| decision latency p50 / p99 / max, ms | {lat['p50']} / {lat['p99']} / {lat['max']} |")
    print(f"| decisions by source | {', '.join(f'{k} {v}' for k, v in sorted(s['decisions_by_source'].items()))} |")
    print(f"| decisions by reason | {', '.join(f'{k} {v}' for k, v in sorted(s['decisions_by_reason'].items()))} |")
    print(f"| training runs | {tr['runs']} ({tr['by_status']}); per building {tr['per_building']['min']}-"
          f"{tr['per_building']['max']}; overlapping {tr['overlapping_pairs']}; max active per building seen "
          f"{tr['max_active_per_building_seen']} |")
    st = s.get("storage", {})
    if st.get("per_building_year_mib"):
        print(f"| Postgres size per building-year, MiB (from bytes per stored row) | "
              f"{', '.join(f'{k} {v}' for k, v in st['per_building_year_mib'].items())} |")
    if tr["duration_s"]:
        print(f"| run duration p50 / max, s | {tr['duration_s']['p50']} / {tr['duration_s']['max']} "
              f"(queue wait p50 {tr['queue_wait_s']['p50']}, max {tr['queue_wait_s']['max']}) |")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command")
    house = sub.add_parser("house", help="(internal) run one house's bridge")
    house.add_argument("--service-url", required=True)
    house.add_argument("--building-id", required=True)
    house.add_argument("--weather", required=True)
    house.add_argument("--seed", type=int, required=True)
    house.add_argument("--start", type=date.fromisoformat, required=True)
    house.add_argument("--end", type=date.fromisoformat, required=True)
    house.add_argument("--timeout", type=float, default=2.0)
    house.add_argument("--result", required=True)
    parser.add_argument("--houses", type=int, default=20)
    parser.add_argument("--days", type=int, default=6, help="simulated days per house (from 2017-06-01)")
    parser.add_argument("--first-training-days", type=int, default=4, help="MODNN_FIRST_TRAINING_DAYS (4 at least)")
    parser.add_argument("--retrain-every-days", type=int, default=1)
    parser.add_argument("--concurrency", type=int, default=4, help="houses simulated at a time")
    parser.add_argument("--replicas", type=int, default=2, help="modnn serve processes")
    parser.add_argument("--workers", type=int, default=2, help="modnn scheduler processes")
    parser.add_argument("--timeout", type=float, default=2.0, help="the bridge's per-request timeout, s")
    parser.add_argument("--quick", action="store_true", help="4 houses x 5 days (development)")
    parser.add_argument("--postgres-url", default=os.environ.get("MODNN_BENCH_POSTGRES_URL", DEFAULT_POSTGRES_URL))
    parser.add_argument("--json", help="write the results here")
    args = parser.parse_args(argv)
    if args.command == "house":
        return run_house(args)
    if args.quick:
        args.houses, args.days = 4, 5
    if args.days <= args.first_training_days:
        parser.error("--days must be more than --first-training-days (a champion must serve some days)")
    summary = run_fleet(args)
    print_summary(summary)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(summary, indent=2))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
