"""Decision latency through HTTP: a real ``modnn serve`` with a trained champion, 1 and 16 clients.

    python -m benchmarks.decision_bench                  # SQLite and Postgres
    python -m benchmarks.decision_bench --backend sqlite --requests 200

Set-up (not timed): two weeks of EnergyPlus testbed readings (baseline on-off,
Denver) are posted through the API; the data trigger queues the first training
run, whose champion (tiny training settings and an open gate: this measures
serving, not model quality) is waited for. Hourly weather forecasts of a
day ahead are posted for every hour of the two weeks, as the bridge does
(336 issues, 32k points: the forecast history a building really has when it
asks, and what a forecast lookup must not scan); before they are, the decision
with the weather by persistence from the readings is timed with one client
(``persistence_1_client``). Before that, decisions are asked every 50 ms from the
moment the champion exists until the control law answers (``first_load``: the
seconds to the policy, the fallbacks' latency meanwhile), and at the end a new
process on the same database does the same (``second_load``: numba's on-disk
cache of the kernel warm). Then ``GET /decision`` for the
interval after the last reading is asked ``--requests`` times per client over
keep-alive connections, and ``GET /healthz`` of the same server the same way:
the ratio says what the decision costs beyond the HTTP stack. Latency is
measured with the standard library's http.client on keep-alive connections
(little of its own per request); the same requests through httpx follow
(``httpx_*``: more per request, the client's own Python). Each decision
is a real one: reads, champion lookup, policy inference, the stored record.
Other processes share the machine: the 1-minute load average is recorded
before each measurement (``load_avg_1m``), and the decisions answered by the
fallback instead of the control law are counted (``fallbacks``).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import csv
import http.client
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.parse
from pathlib import Path

import httpx

from benchmarks.ingest_bench import (
    ADMIN_TOKEN,
    DEFAULT_POSTGRES_URL,
    Server,
    _drop_postgres_database,
    _postgres_database,
)

ADMIN = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
SERVER_ENV = {
    "MODNN_SCHEDULER_IN_PROCESS": "true",
    "MODNN_GATE_MMD_MAX": "10",
    "MODNN_GATE_MAE_MAX_C": "10",
    "MODNN_TRAINING_KINDS": "modnn",
    "MODNN_TRAINING_MAX_EPOCHS": "3",
    "MODNN_POLICY_MAX_EPOCHS": "3",
    "MODNN_RATE_LIMIT_PER_S": "0",
}


def _testbed_readings(tmp: Path) -> list[dict]:
    out = tmp / "bl"
    subprocess.run(
        [sys.executable, "-m", "simulator_bridge.cli", "run", "--controller", "baseline", "--start", "2017-06-01",
         "--end", "2017-06-14", "--out", str(out), "--quiet"],
        check=True, stdout=subprocess.DEVNULL,
    )
    with open(out / "readings.csv") as f:
        return [{k: (v if k == "timestamp" else float(v)) for k, v in row.items()} for row in csv.DictReader(f)]


def _post_forecasts(http: httpx.Client, bid: str, gw: dict[str, str], rows: list[dict]) -> int:
    """Post an issue of 96 points at every hour of ``rows`` (perfect forecasts from the readings, the last
    day repeated past the end); return the number of points posted."""
    import datetime as dt

    ts = [dt.datetime.fromisoformat(r["timestamp"]) for r in rows]
    n = 0
    for i, t in enumerate(ts):
        if t.minute != 0:
            continue
        points = []
        for k in range(1, 97):
            j = i + k if i + k < len(rows) else i + k - 96 * ((i + k - len(rows)) // 96 + 1)
            points.append({"timestamp": (t + dt.timedelta(minutes=15 * k)).isoformat(),
                           "outdoor_temp_c": rows[j]["outdoor_temp_c"], "solar_w_m2": rows[j]["solar_w_m2"]})
        r = http.post(f"/v1/buildings/{bid}/forecasts", json={"issued_at": t.isoformat(), "points": points}, headers=gw)
        r.raise_for_status()
        n += len(points)
    return n


def _setup(http: httpx.Client, rows: list[dict]) -> tuple[str, dict[str, str], str]:
    b = http.post("/v1/buildings", json={"name": "bench", "timezone": "Etc/GMT+7"}, headers=ADMIN)
    b.raise_for_status()
    bid, gw = b.json()["id"], {"Authorization": f"Bearer {b.json()['gateway_token']}"}
    run = None
    for i in range(0, len(rows), 1000):
        r = http.post(f"/v1/buildings/{bid}/readings", json={"readings": rows[i : i + 1000]}, headers=gw)
        r.raise_for_status()
        run = r.json().get("training_run") or run
    if run is None:
        raise SystemExit("the data trigger queued no training run")
    deadline = time.monotonic() + 900
    while time.monotonic() < deadline:
        status = http.get(f"/v1/training-runs/{run['id']}", headers=ADMIN).json()["status"]
        if status in ("succeeded", "failed"):
            break
        time.sleep(1)
    models = http.get(f"/v1/buildings/{bid}/models", headers=ADMIN).json()["models"]
    if not any(m["status"] == "champion" for m in models):
        raise SystemExit(f"no champion after the training run ({status})")
    at = rows[-1]["timestamp"]
    return bid, gw, at


def _until_policy(base: str, bid: str, gw: dict[str, str], at: str, *, every_s: float = 0.05) -> dict:
    """Ask for decisions every ``every_s`` until the control law answers: how long the first load of the
    champion took from the first request, and what the decisions meanwhile (the fallback) cost."""
    latencies: list[float] = []
    started = time.monotonic()
    with httpx.Client(base_url=base, timeout=60) as http:
        while time.monotonic() - started < 120:
            t = time.perf_counter()
            body = http.get(f"/v1/buildings/{bid}/decision", params={"at": at}, headers=gw).json()
            latencies.append((time.perf_counter() - t) * 1000)
            if body["source"] == "policy":
                break
            time.sleep(every_s)
    out = {"policy_after_s": round(time.monotonic() - started, 2), "decisions": len(latencies),
           "fallback_max_ms": round(max(latencies[:-1], default=0.0), 1),
           "fallback_p50_ms": round(statistics.median(latencies[:-1]), 1) if len(latencies) > 1 else None}
    return out


def _latencies(
    base: str,
    path: str,
    params: dict,
    headers: dict,
    clients: int,
    requests: int,
    sources: list[str] | None = None,
    *,
    client: str = "lean",
) -> list[float]:
    """Latencies (ms) of ``requests`` GETs per client; the decisions' ``source`` go to ``sources`` if given.

    ``client``: "lean", the standard library's http.client on a keep-alive connection (little of its
    own per request: what the server's latency is measured with), or "httpx" (more of its own).
    """
    host, port = base.removeprefix("http://").rsplit(":", 1)
    target = f"{path}?{urllib.parse.urlencode(params)}" if params else path

    def lean_loop() -> list[tuple[float, int, bytes]]:
        out = []
        conn = http.client.HTTPConnection(host, int(port), timeout=30)
        try:
            for _ in range(requests):
                t = time.perf_counter()
                conn.request("GET", target, headers=headers)
                response = conn.getresponse()
                body = response.read()
                out.append(((time.perf_counter() - t) * 1000, response.status, body))
        finally:
            conn.close()
        return out

    def httpx_loop() -> list[tuple[float, int, bytes]]:
        out = []
        with httpx.Client(base_url=base, timeout=30) as session:
            for _ in range(requests):
                t = time.perf_counter()
                r = session.get(path, params=params, headers=headers)
                out.append(((time.perf_counter() - t) * 1000, r.status_code, r.content))
        return out

    def client_loop(_: int) -> list[float]:
        timed = lean_loop() if client == "lean" else httpx_loop()
        for _ms, status, body in timed:  # after the clock stopped
            if status != 200:
                raise SystemExit(f"{path}: {status} {body[:300]!r}")
            if sources is not None:
                sources.append(json.loads(body)["source"])
        return [ms for ms, _, _ in timed]

    with concurrent.futures.ThreadPoolExecutor(clients) as pool:
        return [x for part in pool.map(client_loop, range(clients)) for x in part]


def _server_seconds(http: httpx.Client, route: str) -> tuple[float, float]:
    """(sum of seconds, count) the server's own request timer (GET /metrics) holds for GET ``route``:
    the time from the first middleware to the last byte handed to the socket, without the client's."""
    total = count = 0.0
    for line in http.get("/metrics").text.splitlines():
        if line.startswith("modnn_http_request_duration_seconds_") and 'method="GET"' in line and f'route="{route}"' in line:
            if line.startswith("modnn_http_request_duration_seconds_sum"):
                total = float(line.split()[-1])
            elif line.startswith("modnn_http_request_duration_seconds_count"):
                count = float(line.split()[-1])
    return total, count


def _pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(q * (len(xs) - 1))))]


def _mpc_latency(http: httpx.Client, base: str, bid: str, gw: dict[str, str], at: str, requests: int) -> dict:
    """The same decision in the building's "mpc" control mode (the exact MPC: the free response and the LP)."""
    r = http.put(f"/v1/buildings/{bid}/control", json={"mode": "mpc", "reason": "benchmark"}, headers=ADMIN)
    r.raise_for_status()
    served: list[str] = []
    dec = _latencies(base, f"/v1/buildings/{bid}/decision", {"at": at}, gw, 1, requests, served)
    reason = http.get(f"/v1/buildings/{bid}/decision", params={"at": at}, headers=gw).json()["reason"]
    http.put(f"/v1/buildings/{bid}/control", json={"mode": "policy", "reason": "benchmark"}, headers=ADMIN)
    out = {"decision_p50_ms": round(statistics.median(dec), 2), "decision_p99_ms": round(_pct(dec, 0.99), 2),
           "requests": len(dec), "fallbacks": sum(s != "policy" for s in served), "reason": reason}
    print(f"   1 client, mpc mode: {out}", flush=True)
    return out


def _persistence_latency(base: str, bid: str, gw: dict[str, str], at: str, requests: int) -> dict:
    """The decision before any forecast is stored: the weather by persistence from the readings."""
    out: dict = {}
    for client in ("lean", "httpx"):
        served: list[str] = []
        dec = _latencies(base, f"/v1/buildings/{bid}/decision", {"at": at}, gw, 1, requests, served, client=client)
        prefix = "" if client == "lean" else "httpx_"
        out[f"{prefix}decision_p50_ms"] = round(statistics.median(dec), 2)
        out[f"{prefix}decision_p99_ms"] = round(_pct(dec, 0.99), 2)
        out[f"{prefix}fallbacks"] = sum(s != "policy" for s in served)
    print(f"   1 client, no forecast stored (persistence): {out}", flush=True)
    return out


def bench(database_url: str, rows: list[dict], *, requests: int) -> dict:
    server = Server(database_url, extra_env=SERVER_ENV)
    try:
        with httpx.Client(base_url=server.base, timeout=60) as http:
            bid, gw, at = _setup(http, rows)
            result = {"first_load": _until_policy(server.base, bid, gw, at)}
            print(f"  first load of the champion: {result['first_load']}", flush=True)
            result["persistence_1_client"] = _persistence_latency(server.base, bid, gw, at, requests)
            print(f"  posted {_post_forecasts(http, bid, gw, rows)} forecast points", flush=True)
            sources = set()
            for clients in (1, 16):
                n = requests if clients == 1 else max(requests // 4, 20)
                load = os.getloadavg()[0]
                served: list[str] = []
                s0, c0 = _server_seconds(http, "/v1/buildings/{building_id}/decision")
                dec = _latencies(server.base, f"/v1/buildings/{bid}/decision", {"at": at}, gw, clients, n, served)
                s1, c1 = _server_seconds(http, "/v1/buildings/{building_id}/decision")
                h0, hc0 = _server_seconds(http, "/healthz")
                triv = _latencies(server.base, "/healthz", {}, {}, clients, n)
                h1, hc1 = _server_seconds(http, "/healthz")
                # The same, through httpx: what a Python client of that kind adds of its own.
                dec_httpx = _latencies(server.base, f"/v1/buildings/{bid}/decision", {"at": at}, gw, clients, n, served,
                                       client="httpx")
                triv_httpx = _latencies(server.base, "/healthz", {}, {}, clients, n, client="httpx")
                sources.add(http.get(f"/v1/buildings/{bid}/decision", params={"at": at}, headers=gw).json()["source"])
                result[f"{clients}_clients"] = {
                    "decision_p50_ms": round(statistics.median(dec), 2),
                    "decision_p99_ms": round(_pct(dec, 0.99), 2),
                    "healthz_p50_ms": round(statistics.median(triv), 2),
                    "healthz_p99_ms": round(_pct(triv, 0.99), 2),
                    "ratio_p50": round(statistics.median(dec) / statistics.median(triv), 1),
                    # the server's own timer (first middleware to last byte sent), mean over the requests
                    "server_decision_mean_ms": round((s1 - s0) / max(c1 - c0, 1) * 1000, 2),
                    "server_healthz_mean_ms": round((h1 - h0) / max(hc1 - hc0, 1) * 1000, 3),
                    "httpx_decision_p50_ms": round(statistics.median(dec_httpx), 2),
                    "httpx_decision_p99_ms": round(_pct(dec_httpx, 0.99), 2),
                    "httpx_healthz_p50_ms": round(statistics.median(triv_httpx), 2),
                    "requests": len(dec) + len(dec_httpx),
                    "fallbacks": sum(s != "policy" for s in served),  # of both clients' decisions
                    "load_avg_1m": round(load, 2),
                }
                print(f"  {clients:>2} clients: {result[f'{clients}_clients']}", flush=True)
            result["sources"] = sorted(sources)
            result["mpc_1_client"] = _mpc_latency(http, server.base, bid, gw, at, requests)
    finally:
        server.stop()
    # The same champion loaded by a new process (numba's on-disk cache of the kernel is warm now).
    again = Server(database_url, extra_env={**SERVER_ENV, "MODNN_SCHEDULER_IN_PROCESS": "false"})
    try:
        result["second_load"] = _until_policy(again.base, bid, gw, at)
        print(f"  the same champion in a new process: {result['second_load']}", flush=True)
    finally:
        again.stop()
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--backend", choices=["sqlite", "postgres", "both"], default="both")
    parser.add_argument("--requests", type=int, default=300, help="requests per client with 1 client")
    parser.add_argument("--postgres-url", default=DEFAULT_POSTGRES_URL)
    parser.add_argument("--json", help="write the results to this file")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        rows = _testbed_readings(Path(tmp))
        summary = {}
        for backend in (["sqlite", "postgres"] if args.backend == "both" else [args.backend]):
            print(f"{backend}:", flush=True)
            if backend == "sqlite":
                summary[backend] = bench(f"sqlite:///{tmp}/bench.db", rows, requests=args.requests)
            else:
                url, conninfo = _postgres_database(args.postgres_url)
                try:
                    summary[backend] = bench(url, rows, requests=args.requests)
                finally:
                    _drop_postgres_database(url, conninfo)
    print("\n| backend | clients | decision p50 ms | decision p99 ms | /healthz p50 ms | ratio p50 | "
          "server mean ms (decision / healthz) | httpx: decision p50 / p99, /healthz p50 ms | fallbacks | load avg 1 min |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for backend, res in summary.items():
        for clients in (1, 16):
            r = res[f"{clients}_clients"]
            print(f"| {backend} | {clients} | {r['decision_p50_ms']} | {r['decision_p99_ms']} | {r['healthz_p50_ms']} | "
                  f"{r['ratio_p50']} | {r['server_decision_mean_ms']} / {r['server_healthz_mean_ms']} | "
                  f"{r['httpx_decision_p50_ms']} / {r['httpx_decision_p99_ms']}, {r['httpx_healthz_p50_ms']} | "
                  f"{r['fallbacks']}/{r['requests']} | {r['load_avg_1m']} |")
    print("\n| backend | 1 client, decision p50 / p99 ms | forecast stored | weather by persistence | httpx: stored / persistence p50 ms |")
    print("| --- | --- | --- | --- | --- |")
    for backend, res in summary.items():
        f, p = res["1_clients"], res["persistence_1_client"]
        print(f"| {backend} | | {f['decision_p50_ms']} / {f['decision_p99_ms']} | {p['decision_p50_ms']} / {p['decision_p99_ms']} | "
              f"{f['httpx_decision_p50_ms']} / {p['httpx_decision_p50_ms']} |")
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
