"""One closed-loop step through a real ``modnn serve`` (SQLite), call by call, as the bridge makes it.

    python -m benchmarks.step_bench [--steps 384] [--mode mpc] [--three-requests | --alternate]
                                    [--profile out/step_client.prof] [--server-profile out/step_server.txt]

Set-up (not timed): two weeks of EnergyPlus testbed readings (baseline on-off, Denver) through the
API and a champion of tiny training settings (``benchmarks.decision_bench``'s set-up), then the
building's control mode. Then ``--steps`` steps of the next days, each as the bridge's service
controller does it (``simulator_bridge.service_client``): POST the 96-point weather forecast on the
hour, then ONE request, ``POST .../decision`` with the reading that just ended. ``--three-requests``:
the step as before that route (POST the reading, the forecast on the hour, GET the decision).
``--alternate``: both, hour by hour (the steps of an even hour three requests, of an odd hour one;
each kind posts the forecasts of its own hours), so that the other load on the machine falls on both
alike. Reported per kind and call: the client's p50 / mean ms, and the server's own mean per route
(its ``/metrics`` timer, first middleware to the answer's last byte; the forecast's route is both
kinds'); the rest of a call is the client and loopback. ``--profile``
writes the client side's cProfile (CPU time); ``--server-profile`` samples the server during the
timed steps with py-spy (not a dependency: ``pip install py-spy``) and writes its collapsed stacks.

The reference, measured in the same run (this machine's speed moves by half within minutes): the
EnergyPlus summer alone (the bridge's baseline controller, 8,832 steps, the whole process, as
``make bench``), once before the timed steps and once after. Reported: a summer of steps at the
measured mean (``summer_of_steps_s``) and its ratio to the reference's mean
(``x_energyplus_alone``; the target is at most 30).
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
from typing import Any

import httpx

from benchmarks.decision_bench import ADMIN, SERVER_ENV, _setup
from benchmarks.ingest_bench import Server
from benchmarks.run import SUMMER
from gateway.client import ServiceClient
from simulator_bridge.weather import read_epw, resolve_weather

ROUTES = {"readings": ("POST", "/v1/buildings/{building_id}/readings"),
          "forecast": ("POST", "/v1/buildings/{building_id}/forecasts"),
          "decision": ("GET", "/v1/buildings/{building_id}/decision"),
          "decision_post": ("POST", "/v1/buildings/{building_id}/decision")}
CALLS = {"three": ("readings", "forecast", "decision"), "one": ("forecast", "decision_post")}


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


SUMMER_STEPS = 8832  # 2017-06-01..08-31 in 15-minute steps


def _energyplus_summer_s(tmp: Path) -> float:
    """Wall seconds of the EnergyPlus summer alone: the bridge's baseline controller, the whole process."""
    t = time.monotonic()
    subprocess.run([sys.executable, "-m", "simulator_bridge.cli", "run", "--controller", "baseline", "--start",
                    SUMMER[0], "--end", SUMMER[1], "--out", str(tmp / "summer"), "--quiet"], check=True,
                   stdout=subprocess.DEVNULL)
    return time.monotonic() - t


def _py_spy(pid: int, out: str) -> subprocess.Popen:
    exe = shutil.which("py-spy") or str(Path(sys.executable).with_name("py-spy"))
    if not Path(exe).exists():
        raise SystemExit("--server-profile needs py-spy (pip install py-spy)")
    return subprocess.Popen([exe, "record", "--pid", str(pid), "--format", "raw", "--rate", "250", "--threads",
                             "--output", out], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _step(client: ServiceClient, weather: Any, kind: str, r: dict, times: dict[str, list[float]]) -> str:
    """One step as the bridge makes it (``kind`` "one": the forecast on the hour, then POST /decision
    with the reading; "three": POST the reading, the forecast on the hour, GET the decision); the
    calls' times go to ``times``; returns the decision's source."""
    at = dt.datetime.fromisoformat(r["timestamp"])
    t1 = time.perf_counter()
    if kind == "three":
        client.post_readings([r])
        t2 = time.perf_counter()
        times["readings"].append(t2 - t1)
        t1 = t2
    if at.minute == 0:
        client.post_forecast(at, weather.forecast_points(at, 96))
        t2 = time.perf_counter()
        times["forecast"].append(t2 - t1)
        t1 = t2
    if kind == "three":
        source = client.get_decision(at)["source"]
        times["decision"].append(time.perf_counter() - t1)
    else:
        source = client.post_decision(at, [r])["source"]
        times["decision_post"].append(time.perf_counter() - t1)
    return str(source)


def _timed(http: httpx.Client, client: ServiceClient, weather: Any, steps: list[tuple[str, dict]]) -> dict:
    """``steps`` as (kind, reading): per kind and call the client's p50 / mean and the server's mean."""
    kinds = list(dict.fromkeys(kind for kind, _ in steps))
    routes = list(dict.fromkeys(c for kind in kinds for c in CALLS[kind]))
    before = {c: _server_seconds(http, *ROUTES[c]) for c in routes}
    times: dict[str, dict[str, list[float]]] = {kind: {c: [] for c in CALLS[kind]} for kind in kinds}
    sources: dict[str, dict[str, int]] = {kind: {} for kind in kinds}
    cpu = dict.fromkeys(kinds, 0.0)
    load = os.getloadavg()[0]
    for kind, r in steps:
        c0 = time.process_time()
        source = _step(client, weather, kind, r, times[kind])
        cpu[kind] += time.process_time() - c0
        sources[kind][source] = sources[kind].get(source, 0) + 1
    after = {c: _server_seconds(http, *ROUTES[c]) for c in routes}
    server = {c: 1000 * (after[c][0] - before[c][0]) / max(after[c][1] - before[c][1], 1) for c in routes}
    out: dict = {"load_avg_1m": round(load, 2)}
    for kind in kinds:
        n = sum(1 for k, _ in steps if k == kind)
        out[kind] = {"steps": n, "sources": sources[kind], "client_cpu_ms_per_step": round(1000 * cpu[kind] / n, 2)}
        for c, ts in times[kind].items():
            out[kind][c] = {"calls": len(ts), "p50_ms": round(1000 * statistics.median(ts), 2),
                            "mean_ms": round(1000 * statistics.fmean(ts), 2), "server_mean_ms": round(server[c], 2)}
        out[kind]["step_mean_ms"] = round(1000 * sum(sum(ts) for ts in times[kind].values()) / n, 2)
    return out


def bench(steps: int, mode: str, profile: str | None, server_profile: str | None = None, *,
          kinds: tuple[str, ...] = ("one",)) -> dict:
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
                reference = [_energyplus_summer_s(Path(tmp))]
                prof = cProfile.Profile(time.process_time) if profile else None
                spy = _py_spy(server.proc.pid, server_profile) if server_profile and server.proc else None
                if spy:
                    time.sleep(1.0)  # py-spy attaches
                if prof:
                    prof.enable()
                out = _timed(http, client, weather, [
                    (kinds[dt.datetime.fromisoformat(r["timestamp"]).hour % len(kinds)], r) for r in rest])
                if prof:
                    prof.disable()
                    prof.dump_stats(profile)
                if spy:
                    spy.send_signal(2)  # SIGINT: py-spy writes what it sampled
                    spy.wait(timeout=60)
                client.close()
                reference.append(_energyplus_summer_s(Path(tmp)))
        finally:
            server.stop()
    eplus = statistics.fmean(reference)
    for kind in kinds:
        summer = SUMMER_STEPS * out[kind]["step_mean_ms"] / 1000
        out[kind]["summer_of_steps_s"] = round(summer, 1)
        out[kind]["x_energyplus_alone"] = round(summer / eplus, 1)
    return {"steps": len(rest), "mode": mode, "energyplus_summer_s": [round(r, 2) for r in reference], **out}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=384, help="steps after the two weeks (default 384: 4 days)")
    ap.add_argument("--mode", choices=("policy", "mpc"), default="mpc")
    how = ap.add_mutually_exclusive_group()
    how.add_argument("--three-requests", action="store_true",
                     help="the step as before POST /decision: POST the reading, GET the decision")
    how.add_argument("--alternate", action="store_true",
                     help="both steps, hour by hour (three requests in even hours, one in odd hours)")
    ap.add_argument("--profile", help="write the client side's cProfile here")
    ap.add_argument("--server-profile", help="write the server's py-spy samples (collapsed stacks) here")
    args = ap.parse_args(argv)
    kinds = ("three", "one") if args.alternate else ("three",) if args.three_requests else ("one",)
    print(json.dumps(bench(args.steps, args.mode, args.profile, args.server_profile, kinds=kinds), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
