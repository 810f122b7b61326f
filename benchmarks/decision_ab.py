"""Decision latency of two checkouts of the service, side by side: one client alternating requests.

    python -m benchmarks.decision_ab --old ../modnn-before                 # against this checkout
    python -m benchmarks.decision_ab --old ../a --new ../b --requests 3000 --json ab.json

This machine's speed moves by tens of percent within minutes, more than most changes to a decision
move it, so two benchmark runs one after the other compare the machine, not the code. Here both
servers run at once, each a real ``modnn serve`` of its checkout on its own copy of one database (a
building with a trained champion, a fortnight of hourly forecasts, control mode ``mpc``: the
``decision_bench`` set-up, built once by this checkout), and one lean client (http.client, keep-alive)
asks each in turn for the same decision, A B B A A B ...: the two see the same moments of the
machine, and only one computes at a time. ``--old`` and ``--new`` the same checkout (an A/A run)
shows the method's own spread (a p50 ratio of 0.99 here). Both checkouts must share the database
schema (the same migrations): the database is built once, by this checkout, and each server starts on
a copy of it.

Reported: p10 / p50 / p90 / p99 ms per checkout, the p50 ratio new / old, and the decisions' sources
(all ``policy`` when both served the champion's plan).
"""

from __future__ import annotations

import argparse
import http.client
import json
import shutil
import statistics
import sys
import tempfile
import time
import urllib.parse
from pathlib import Path

import httpx

from benchmarks.decision_bench import (
    ADMIN,
    SERVER_ENV,
    _pct,
    _post_forecasts,
    _setup,
    _testbed_readings,
    _until_policy,
)
from benchmarks.ingest_bench import ADMIN_TOKEN, Server
from service.procs import REPO, ServeProcess, service_env


def _trained_database(tmp: Path) -> tuple[Path, str, dict[str, str], str]:
    """A SQLite database with a trained champion, the forecasts and mode mpc (decision_bench's set-up)."""
    rows = _testbed_readings(tmp)
    db = tmp / "trained.db"
    server = Server(f"sqlite:///{db}", extra_env=SERVER_ENV)
    try:
        with httpx.Client(base_url=server.base, timeout=60) as http:
            bid, gw, at = _setup(http, rows)
            _until_policy(server.base, bid, gw, at)
            _post_forecasts(http, bid, gw, rows)
            r = http.put(f"/v1/buildings/{bid}/control", json={"mode": "mpc", "reason": "benchmark"}, headers=ADMIN)
            r.raise_for_status()
    finally:
        server.stop()  # a clean stop checkpoints the WAL into the file
    return db, bid, gw, at


def _pcts(xs: list[float]) -> dict[str, float]:
    """p10 / p50 / p90 / p99 as decision_bench reports them (its ``_pct``; the median for p50)."""
    return {"p10_ms": round(_pct(xs, 0.10), 3), "p50_ms": round(statistics.median(xs), 3),
            "p90_ms": round(_pct(xs, 0.90), 3), "p99_ms": round(_pct(xs, 0.99), 3)}


def bench(old: Path, new: Path, *, requests: int, warm_up: int = 400) -> dict:
    with tempfile.TemporaryDirectory(prefix="modnn-decision-ab-") as name:
        tmp = Path(name)
        print("setting up: two weeks of testbed readings, a trained champion, the forecasts ...", flush=True)
        db, bid, gw, at = _trained_database(tmp)
        servers: dict[str, ServeProcess] = {}
        try:
            for tag, src in (("old", old), ("new", new)):
                copy = tmp / f"{tag}.db"
                shutil.copy(db, copy)
                env = service_env(f"sqlite:///{copy}", ADMIN_TOKEN, **{**SERVER_ENV, "MODNN_SCHEDULER_IN_PROCESS": "false",
                                                                         "PYTHONPATH": str(src)})
                servers[tag] = ServeProcess(env, tmp / f"{tag}.log", ready_path="/readyz", cwd=src, timeout_s=60.0).start()
            target = f"/v1/buildings/{bid}/decision?{urllib.parse.urlencode({'at': at})}"
            conns = {tag: http.client.HTTPConnection("127.0.0.1", s.port, timeout=30) for tag, s in servers.items()}

            def ask(tag: str) -> tuple[float, str]:
                conn = conns[tag]
                t = time.perf_counter()
                conn.request("GET", target, headers=gw)
                response = conn.getresponse()
                body = response.read()
                ms = (time.perf_counter() - t) * 1000
                if response.status != 200:
                    raise SystemExit(f"{tag}: {response.status} {body[:300]!r}")
                return ms, json.loads(body)["source"]

            for _ in range(warm_up):  # both load the champion and warm their caches
                for tag in servers:
                    ask(tag)
            latencies: dict[str, list[float]] = {"old": [], "new": []}
            sources: dict[str, set[str]] = {"old": set(), "new": set()}
            for i in range(requests):
                for tag in (("old", "new") if i % 2 == 0 else ("new", "old")):
                    ms, source = ask(tag)
                    latencies[tag].append(ms)
                    sources[tag].add(source)
        finally:
            for s in servers.values():
                s.stop()
    out = {tag: {**_pcts(latencies[tag]), "sources": sorted(sources[tag])} for tag in ("old", "new")}
    out["p50_ratio_new_over_old"] = round(out["new"]["p50_ms"] / out["old"]["p50_ms"], 3)
    out["requests_each"] = requests
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--old", type=Path, required=True, help="the other checkout (its repository root)")
    parser.add_argument("--new", type=Path, default=REPO, help="default: this checkout")
    parser.add_argument("--requests", type=int, default=3000, help="requests to each server")
    parser.add_argument("--json", help="write the results to this file")
    args = parser.parse_args(argv)
    for p in (args.old, args.new):
        if not (p / "service" / "cli.py").is_file():
            parser.error(f"{p} is not a checkout of this service (no service/cli.py)")
    result = bench(args.old.resolve(), args.new.resolve(), requests=args.requests)
    for tag in ("old", "new"):
        print(f"{tag}: {result[tag]}")
    print(f"p50 new / old: {result['p50_ratio_new_over_old']}")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
