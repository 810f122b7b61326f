"""Ingestion throughput through HTTP: a real ``modnn serve`` process over loopback, 1000-row batches.

    python -m benchmarks.ingest_bench                 # SQLite and Postgres, 5 runs of 20 batches each
    python -m benchmarks.ingest_bench --backend sqlite --runs 3

Each run posts ``--batches`` batches of ``--batch-rows`` NEW readings one after the
other over one keep-alive connection (bodies are serialised before the clock
starts, so the client's JSON encoding is not counted) and reports readings/s;
then re-posts the same batches (every row ``unchanged``: the idempotent path).
The median over runs is printed. The server runs as in production (one uvicorn
process, access log off) without its scheduler and its serving warm-up: the first fortnight's
data queues a training run, which would otherwise train beside the runs that follow, and the
warm-up's imports and kernel compilation take the first seconds. Postgres gets a throw-away database, dropped afterwards.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
import uuid
from datetime import UTC, datetime, timedelta
from pathlib import Path

import httpx

from service.procs import ServeProcess, service_env

ADMIN_TOKEN = "bench-admin-token-0123456789abcdef"
DEFAULT_POSTGRES_URL = "postgresql+psycopg://postgres@127.0.0.1:5432/postgres"
T0 = datetime(2020, 1, 1, tzinfo=UTC)


def _batch(start_step: int, rows: int) -> bytes:
    readings = []
    for i in range(start_step, start_step + rows):
        ts = T0 + timedelta(minutes=15 * i)
        readings.append(
            {
                "timestamp": ts.isoformat(),
                "zone_temp_c": 22.0 + (i % 50) / 10,
                "outdoor_temp_c": 20.0 + (i % 70) / 5,
                "solar_w_m2": float((i * 37) % 900),
                "occupancy": (i % 5) / 4,
                "hvac_power_w": -1500.0 - (i % 11) * 100,
                "supply_airflow_m3s": 0.01 * (i % 17),
            }
        )
    return json.dumps({"readings": readings}).encode()


class Server(ServeProcess):
    """A started ``modnn serve`` child on a free loopback port: access log off, as in production.

    Ready on /readyz (60 s). Its output goes to a log in a temporary directory: quoted by the
    error if it does not start, echoed to stderr by ``stop()`` if it is not empty, then removed.
    """

    def __init__(self, database_url: str, extra_env: dict[str, str] | None = None) -> None:
        self._log_dir = tempfile.TemporaryDirectory(prefix="modnn-bench-serve-")
        env = service_env(database_url, ADMIN_TOKEN, **(extra_env or {}))
        super().__init__(env, Path(self._log_dir.name) / "serve.log", ready_path="/readyz", timeout_s=60.0,
                         stop_timeout_s=15.0)
        self.start()

    def stop(self, timeout_s: float | None = None) -> int | None:
        code = super().stop(timeout_s)
        logged = self.log()
        if logged.strip():
            print(f"modnn serve on port {self.port} logged:\n{logged[-4000:]}", file=sys.stderr, flush=True)
        self._log_dir.cleanup()
        return code


def _post_all(
    http: httpx.Client, url: str, headers: dict[str, str], bodies: list[bytes], expect: str
) -> float:
    start = time.perf_counter()
    for body in bodies:
        response = http.post(url, content=body, headers=headers)
        if response.status_code != 200:
            raise SystemExit(f"POST failed: {response.status_code} {response.text[:500]}")
        counts = response.json()
        if counts[expect] == 0:
            raise SystemExit(f"unexpected counts {counts} (expected {expect})")
    return time.perf_counter() - start


def bench(database_url: str, *, runs: int, batches: int, batch_rows: int) -> dict[str, list[float]]:
    """Run the benchmark against one database; return readings/s per run for 'insert' and 'unchanged'."""
    # No scheduler in the server: the training run the first batches' data queues stays queued (each
    # batch still checks the data trigger, as in production) instead of taking a core beside the runs.
    # No serving warm-up: its imports and kernel compilation (seconds, for decisions) would hold the
    # GIL beside the first runs.
    server = Server(database_url, extra_env={"MODNN_SCHEDULER_IN_PROCESS": "false", "MODNN_SERVING_WARM_UP": "false"})
    try:
        with httpx.Client(base_url=server.base, timeout=60) as http:
            created = http.post(
                "/v1/buildings",
                json={"name": "bench", "timezone": "UTC"},
                headers={"Authorization": f"Bearer {ADMIN_TOKEN}"},
            )
            created.raise_for_status()
            building = created.json()
            url = f"/v1/buildings/{building['id']}/readings"
            headers = {
                "Authorization": f"Bearer {building['gateway_token']}",
                "Content-Type": "application/json",
            }
            # Warm-up (imports, pools, statement caches): not counted.
            _post_all(http, url, headers, [_batch(-2 * batch_rows, batch_rows)], "inserted")
            results: dict[str, list[float]] = {"insert": [], "unchanged": []}
            for run in range(runs):
                first = run * batches * batch_rows
                bodies = [_batch(first + b * batch_rows, batch_rows) for b in range(batches)]
                rows = batches * batch_rows
                results["insert"].append(rows / _post_all(http, url, headers, bodies, "inserted"))
                results["unchanged"].append(rows / _post_all(http, url, headers, bodies, "unchanged"))
                print(
                    f"  run {run + 1}: insert {results['insert'][-1]:,.0f}/s, "
                    f"re-post {results['unchanged'][-1]:,.0f}/s",
                    flush=True,
                )
            return results
    finally:
        server.stop()


def _postgres_database(admin_url: str) -> tuple[str, str]:
    import psycopg
    from sqlalchemy import make_url

    url = make_url(admin_url)
    name = f"modnn_bench_{uuid.uuid4().hex[:10]}"
    conninfo = f"host={url.host or '127.0.0.1'} port={url.port or 5432} user={url.username or 'postgres'} dbname={url.database or 'postgres'}"
    if url.password:
        conninfo += f" password={url.password}"
    with psycopg.connect(conninfo, autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    return url.set(drivername="postgresql+psycopg", database=name).render_as_string(
        hide_password=False
    ), conninfo


def _drop_postgres_database(url: str, conninfo: str) -> None:
    """Drop the database ``_postgres_database`` created (its URL and the admin conninfo it returned)."""
    import psycopg

    with psycopg.connect(conninfo, autocommit=True) as conn:
        conn.execute(f'DROP DATABASE IF EXISTS "{url.rsplit("/", 1)[1]}" WITH (FORCE)')


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--backend", choices=["sqlite", "postgres", "both"], default="both")
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--batches", type=int, default=20, help="batches per run")
    parser.add_argument("--batch-rows", type=int, default=1000)
    parser.add_argument(
        "--postgres-url", default=os.environ.get("MODNN_BENCH_POSTGRES_URL", DEFAULT_POSTGRES_URL)
    )
    args = parser.parse_args(argv)

    backends = ["sqlite", "postgres"] if args.backend == "both" else [args.backend]
    summary = {}
    for backend in backends:
        print(f"{backend}: {args.runs} runs x {args.batches} batches x {args.batch_rows} rows", flush=True)
        if backend == "sqlite":
            with tempfile.TemporaryDirectory() as tmp:
                summary[backend] = bench(
                    f"sqlite:///{tmp}/bench.db",
                    runs=args.runs,
                    batches=args.batches,
                    batch_rows=args.batch_rows,
                )
        else:
            url, conninfo = _postgres_database(args.postgres_url)
            try:
                summary[backend] = bench(
                    url, runs=args.runs, batches=args.batches, batch_rows=args.batch_rows
                )
            finally:
                _drop_postgres_database(url, conninfo)
    print()
    print(f"{'backend':<10} {'insert readings/s (median)':>28} {'re-post readings/s (median)':>29}")
    for backend, results in summary.items():
        print(
            f"{backend:<10} {statistics.median(results['insert']):>28,.0f} {statistics.median(results['unchanged']):>29,.0f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
