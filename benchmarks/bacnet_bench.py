"""The BACnet path's cost: the gateway per interval and the wall time of a summer through BACnet.

    python -m benchmarks.bacnet_bench                          # the Denver summer (8832 intervals)
    python -m benchmarks.bacnet_bench --start 2017-07-01 --end 2017-07-07 --with-http --json out/bacnet.json

Three processes on loopback, as the testbed runs them: `modnn serve` (SQLite, a new building, no
training: every decision is the service's fallback, which the gateway writes with
on_fallback = "write", so every interval writes both commands), `modnn-bridge run --controller
bacnet` (the device) and `modnn-gateway run` on the device's simulated clock. Printed: the
gateway's cost per interval (from seeing the interval's tick to its acknowledgement: reading the
points, posting the reading, the decision, writing the commands) as median and p99 with its parts,
the device's wait for the gateway, and the wall time of the whole device process. --with-http
runs the same days through the HTTP bridge (`--controller service`) afterwards for comparison.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx

from gateway.house import simulated_house_toml
from service.procs import REPO, ServeProcess, service_env

ADMIN_TOKEN = "bench-admin-token-0123456789abcdef"


def _udp_port(host: str) -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def _building(base: str, name: str) -> tuple[str, str]:
    r = httpx.post(f"{base}/v1/buildings", json={"name": name, "timezone": "Etc/GMT+7"},
                   headers={"Authorization": f"Bearer {ADMIN_TOKEN}"}, timeout=30)
    r.raise_for_status()
    return r.json()["id"], r.json()["gateway_token"]


def run(start: str, end: str, with_http: bool, tmp: Path) -> dict[str, Any]:
    """One measured run; returns the figures."""
    env = service_env(f"sqlite:///{tmp / 'modnn.db'}", ADMIN_TOKEN, MODNN_FIRST_TRAINING_DAYS="3650",
                      MODNN_RETRAIN_CRON="off", MODNN_RATE_LIMIT_PER_S="0", MODNN_SCHEDULER_IN_PROCESS="false")
    out: dict[str, Any] = {"start": start, "end": end, "load_before": os.getloadavg()[0]}
    with ServeProcess(env, tmp / "serve.log") as api:
        building_id, token = _building(api.base, "bacnet bench")
        device_address = f"127.0.0.1:{_udp_port('127.0.0.1')}"
        config = tmp / "gateway.toml"
        config.write_text(simulated_house_toml(
            device_address=device_address, gateway_address=f"127.0.0.2:{_udp_port('127.0.0.2')}",
            service_url=api.base, building_id=building_id, on_fallback="write", spool=str(tmp / "spool.jsonl")))
        gw_env = {k: v for k, v in os.environ.items() if not k.startswith("MODNN_")} | {"MODNN_GATEWAY_TOKEN": token}
        with open(tmp / "gateway.log", "wb") as log:
            gateway = subprocess.Popen(
                [sys.executable, "-m", "gateway.cli", "run", "--config", str(config), "--stats",
                 str(tmp / "stats.json"), "--log-level", "warning"], cwd=REPO, env=gw_env, stdout=log,
                stderr=subprocess.STDOUT)
        try:
            t0 = time.monotonic()
            device = subprocess.run(
                [sys.executable, "-m", "simulator_bridge.cli", "run", "--controller", "bacnet", "--bacnet-address",
                 device_address, "--out", str(tmp / "device"), "--start", start, "--end", end, "--quiet"],
                cwd=REPO, capture_output=True, timeout=7200)
            out["bacnet_process_wall_s"] = round(time.monotonic() - t0, 1)
            if device.returncode != 0:
                raise RuntimeError(device.stderr.decode()[-3000:])
        finally:
            gateway.send_signal(signal.SIGTERM)
            gateway.wait(60)
        stats = json.loads((tmp / "stats.json").read_text())
        kpis = json.loads((tmp / "device" / "kpis.json").read_text())
        out.update(
            intervals=stats["intervals"], readings_posted=stats["readings_posted"],
            gateway_ms_median=stats["cost_ms_median"], gateway_ms_p99=stats["cost_ms_p99"],
            gateway_ms_mean=stats["cost_ms_mean"], gateway_ms_max=stats["cost_ms_max"],
            bacnet_read_ms_median=stats["bacnet_read_ms_median"], http_ms_median=stats["http_ms_median"],
            bacnet_write_ms_median=stats["bacnet_write_ms_median"],
            device_wait_ms_median=kpis["bacnet"]["gateway_wait_ms_median"],
            eplus_run_wall_s=kpis["eplus_run_wall_time_s"], steps=kpis["steps"],
            step_timeouts=kpis["bacnet"]["step_timeouts"],
        )
        if with_http:
            http_id, http_token = _building(api.base, "http bench")
            t0 = time.monotonic()
            http = subprocess.run(
                [sys.executable, "-m", "simulator_bridge.cli", "run", "--controller", "service", "--service-url",
                 api.base, "--building-id", http_id, "--token", http_token, "--out", str(tmp / "http"), "--start",
                 start, "--end", end, "--quiet"], cwd=REPO, capture_output=True, timeout=7200)
            if http.returncode != 0:
                raise RuntimeError(http.stderr.decode()[-3000:])
            out["http_process_wall_s"] = round(time.monotonic() - t0, 1)
            http_kpis = json.loads((tmp / "http" / "kpis.json").read_text())
            out["http_ms_per_step_mean"] = http_kpis.get("controller_ms_per_step_mean")
    out["load_after"] = os.getloadavg()[0]
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--start", default="2017-06-01")
    parser.add_argument("--end", default="2017-08-31")
    parser.add_argument("--with-http", action="store_true", help="also run the HTTP bridge on the same days")
    parser.add_argument("--json", type=Path, help="write the figures here")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="bacnet-bench-") as tmp:
        figures = run(args.start, args.end, args.with_http, Path(tmp))
    print(f"{figures['steps']} intervals {args.start}..{args.end} through BACnet "
          f"(load average {figures['load_before']:.2f} before, {figures['load_after']:.2f} after)")
    print(f"  gateway per interval: median {figures['gateway_ms_median']} ms, p99 {figures['gateway_ms_p99']} ms "
          f"(mean {figures['gateway_ms_mean']}, max {figures['gateway_ms_max']}); medians of its parts: BACnet read "
          f"{figures['bacnet_read_ms_median']}, HTTP {figures['http_ms_median']}, BACnet writes "
          f"{figures['bacnet_write_ms_median']} ms")
    print(f"  device waits for the gateway: median {figures['device_wait_ms_median']} ms per interval; "
          f"step timeouts {figures['step_timeouts']}")
    print(f"  wall: device process {figures['bacnet_process_wall_s']} s (EnergyPlus run {figures['eplus_run_wall_s']} s)")
    if "http_process_wall_s" in figures:
        print(f"  the same days through the HTTP bridge: {figures['http_process_wall_s']} s "
              f"({figures['http_ms_per_step_mean']} ms per step mean)")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(figures, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
