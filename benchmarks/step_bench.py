"""One closed-loop step through a real ``modnn serve`` (SQLite), call by call, as the bridge makes it.

    python -m benchmarks.step_bench [--steps 384] [--mode mpc] [--profile out/step_client.prof]
                                    [--server-profile out/step_server.txt]

Set-up (not timed): two weeks of EnergyPlus testbed readings (baseline on-off, Denver) through the
API and a champion of tiny training settings (``benchmarks.decision_bench``'s set-up), then the
building's control mode. Then ``--steps`` steps of the next days, each as the bridge's service
controller does it (``simulator_bridge.service_client``): POST the one reading that just ended, POST
the 96-point weather forecast on the hour, GET the decision for the interval. Reported per call: the
client's p50 / mean ms, and the server's own mean per route (its ``/metrics`` timer, first
middleware to the answer's last byte); the rest of a call is the client and loopback. ``--profile``
writes the client side's cProfile (CPU time); ``--server-profile`` samples the server during the
timed steps with py-spy (not a dependency: ``pip install py-spy``) and writes its collapsed stacks.
"""

from __future__ import annotations

import argparse
import cProfile
import csv
import datetime as dt
import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

from benchmarks.decision_bench import ADMIN, SERVER_ENV, _setup
from benchmarks.ingest_bench import Server
from gateway.client import ServiceClient
from simulator_bridge.weather import read_epw, resolve_weather

ROUTES = {"readings": ("POST", "/v1/buildings/{building_id}/readings"),
          "forecast": ("POST", "/v1/buildings/{building_id}/forecasts"),
          "decision": ("GET", "/v1/buildings/{building_id}/decision")}


def _server_seconds(http: httpx.Client, method: str, route: str) -> tuple[float, float]:
    """(sum of seconds, count) of the server's own request timer (GET /metrics) for ``method route``."""
    total = count = 0.0
    for line in http.get("/metrics").text.splitlines():
        if f'method="{method}"' in line and f'route="{route}"' in line:
            if line.startswith("modnn_http_request_duration_seconds_sum"):
                total = float(line.split()[-1])
            elif line.startswith("modnn_http_request_duration_seconds_count"):
                count = float(line.split()[-1])
    return total, count


def _readings(tmp: Path, end: str) -> list[dict]:
    out = tmp / "bl"
    subprocess.run([sys.executable, "-m", "simulator_bridge.cli", "run", "--controller", "baseline", "--start",
                    "2017-06-01", "--end", end, "--out", str(out), "--quiet"], check=True, stdout=subprocess.DEVNULL)
    with open(out / "readings.csv") as f:
        return [{k: (v if k == "timestamp" else float(v)) for k, v in row.items()} for row in csv.DictReader(f)]


def _py_spy(pid: int, out: str) -> subprocess.Popen:
    exe = shutil.which("py-spy") or str(Path(sys.executable).with_name("py-spy"))
    if not Path(exe).exists():
        raise SystemExit("--server-profile needs py-spy (pip install py-spy)")
    return subprocess.Popen([exe, "record", "--pid", str(pid), "--format", "raw", "--rate", "250", "--threads",
                             "--output", out], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def bench(steps: int, mode: str, profile: str | None, server_profile: str | None = None) -> dict:
    with tempfile.TemporaryDirectory(prefix="modnn-step-bench-") as tmp:
        end = dt.date(2017, 6, 15) + dt.timedelta(days=math.ceil(steps / 96))
        rows = _readings(Path(tmp), end.isoformat())
        first, rest = rows[: 14 * 96], rows[14 * 96 :][:steps]
        server = Server(f"sqlite:///{Path(tmp) / 'step.db'}", extra_env=SERVER_ENV)
        try:
            with httpx.Client(base_url=server.base, timeout=60) as http:
                bid, gw, _ = _setup(http, first)
                http.put(f"/v1/buildings/{bid}/control", json={"mode": mode, "reason": "benchmark"},
                         headers=ADMIN).raise_for_status()
                client = ServiceClient(server.base, bid, gw["Authorization"].split()[1])
                weather = read_epw(resolve_weather("usa_co_denver"))
                # Warm-up: the champion's first load, out of the timed steps.
                for _ in range(50):
                    if client.get_decision(dt.datetime.fromisoformat(rest[0]["timestamp"]))["source"] == "policy":
                        break
                    time.sleep(0.2)
                before = {k: _server_seconds(http, *r) for k, r in ROUTES.items()}
                times: dict[str, list[float]] = {k: [] for k in ROUTES}
                sources: dict[str, int] = {}
                prof = cProfile.Profile(time.process_time) if profile else None
                spy = _py_spy(server.proc.pid, server_profile) if server_profile and server.proc else None
                if spy:
                    time.sleep(1.0)  # py-spy attaches
                load = os.getloadavg()[0]
                c0 = time.process_time()
                if prof:
                    prof.enable()
                for r in rest:
                    at = dt.datetime.fromisoformat(r["timestamp"])
                    t0 = time.perf_counter()
                    client.post_readings([r])
                    t1 = time.perf_counter()
                    times["readings"].append(t1 - t0)
                    if at.minute == 0:
                        client.post_forecast(at, weather.forecast_points(at, 96))
                        t2 = time.perf_counter()
                        times["forecast"].append(t2 - t1)
                        t1 = t2
                    source = client.get_decision(at)["source"]
                    times["decision"].append(time.perf_counter() - t1)
                    sources[source] = sources.get(source, 0) + 1
                if prof:
                    prof.disable()
                    prof.dump_stats(profile)
                if spy:
                    spy.send_signal(2)  # SIGINT: py-spy writes what it sampled
                    spy.wait(timeout=60)
                client_cpu = time.process_time() - c0
                after = {k: _server_seconds(http, *r) for k, r in ROUTES.items()}
                client.close()
        finally:
            server.stop()
    out: dict = {"steps": len(rest), "mode": mode, "sources": sources, "load_avg_1m": round(load, 2),
                 "client_cpu_ms_per_step": round(1000 * client_cpu / max(len(rest), 1), 2)}
    total = 0.0
    for k, ts in times.items():
        (s0, c0_), (s1, c1) = before[k], after[k]
        out[k] = {"calls": len(ts), "p50_ms": round(1000 * statistics.median(ts), 2),
                  "mean_ms": round(1000 * statistics.fmean(ts), 2),
                  "server_mean_ms": round(1000 * (s1 - s0) / max(c1 - c0_, 1), 2)}
        total += sum(ts)
    out["step_mean_ms"] = round(1000 * total / max(len(rest), 1), 2)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=384, help="steps after the two weeks (default 384: 4 days)")
    ap.add_argument("--mode", choices=("policy", "mpc"), default="mpc")
    ap.add_argument("--profile", help="write the client side's cProfile here")
    ap.add_argument("--server-profile", help="write the server's py-spy samples (collapsed stacks) here")
    args = ap.parse_args(argv)
    print(json.dumps(bench(args.steps, args.mode, args.profile, args.server_profile), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
