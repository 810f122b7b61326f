"""`make bench`: run the benchmark suite on this machine and write its numbers to one JSON file.

    python -m benchmarks.run --out benchmarks/results.json [--quick]

Runs, each as its own process so one cannot disturb another's memory or threads:
- ingestion readings/s through HTTP, SQLite and Postgres (benchmarks.ingest_bench);
- decision latency p50/p99 at 1 and 16 clients with the ratio to /healthz (benchmarks.decision_bench);
- ModNN, LSTM and control-law training time on 14/30/60 days of the EnergyPlus summer
  (benchmarks/train_bench.py --policy);
- the EnergyPlus summer alone (baseline controller in the bridge), the reference for the
  closed loop's wall time (`modnn demo` reports its own).
Not included yet: the multi-building fleet run of issue 10.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _run(cmd: list[str]) -> tuple[str, float]:
    print("$", " ".join(cmd), flush=True)
    t = time.monotonic()
    out = subprocess.run(cmd, cwd=REPO, check=True, capture_output=True, text=True).stdout
    print(out, flush=True)
    return out, time.monotonic() - t


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="benchmarks/results.json")
    ap.add_argument("--quick", action="store_true", help="fewer runs and requests")
    args = ap.parse_args(argv)
    py = sys.executable
    results: dict = {"machine": {"cores": __import__("os").cpu_count()}}
    with tempfile.TemporaryDirectory() as tmp:
        summer = Path(tmp) / "summer"
        _, secs = _run([py, "-m", "simulator_bridge.cli", "run", "--controller", "baseline", "--out", str(summer),
                        "--quiet"])
        results["energyplus_summer_baseline_process_s"] = round(secs, 2)
        ingest, _ = _run([py, "-m", "benchmarks.ingest_bench", "--runs", "3" if args.quick else "5"])
        results["ingest_output"] = ingest.strip().splitlines()[-6:]
        dec_json = Path(tmp) / "decision.json"
        _run([py, "-m", "benchmarks.decision_bench", "--requests", "100" if args.quick else "300",
              "--json", str(dec_json)])
        results["decision_latency"] = json.loads(dec_json.read_text())
        train_json = Path(tmp) / "train.json"
        _run([py, "benchmarks/train_bench.py", "--readings", str(summer / "readings.csv"), "--policy",
              "--json", str(train_json)])
        results["training"] = json.loads(train_json.read_text())
    Path(args.out).write_text(json.dumps(results, indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
