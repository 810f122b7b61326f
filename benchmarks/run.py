"""`make bench`: run the benchmark suite on this machine, write its numbers to one JSON file and the table of docs/benchmarks.md.

    python -m benchmarks.run --out benchmarks/results.json [--quick] [--readme docs/benchmarks.md | --no-readme]
    python -m benchmarks.run --render-only        # re-render the table from an existing results JSON

Runs, each as its own process so one cannot disturb another's memory or threads:
- ingestion readings/s through HTTP, SQLite and Postgres (benchmarks.ingest_bench);
- decision latency p50/p99 at 1 and 16 clients with the ratio to /healthz (benchmarks.decision_bench);
- ModNN, LSTM and control-law training time on 14/30/60 days of the EnergyPlus summer
  (benchmarks/train_bench.py --policy);
- the EnergyPlus summer alone (baseline controller in the bridge), the reference for the
  closed loop's wall time (`modnn demo` reports its own in kpis.json: `wall_seconds`);
- the fleet: 20 houses through two API replicas and two training workers on one Postgres
  (benchmarks.fleet_bench; --quick: 4 houses).
The load average is recorded before and after each one (the machine is shared: every number is
read beside it). The Markdown table goes into docs/benchmarks.md between ``<!-- bench:start -->`` and
``<!-- bench:end -->``; nothing else of the page is touched.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
START_MARK = "<!-- bench:start -->"
END_MARK = "<!-- bench:end -->"
# The demo's own record of a closed-loop run (the newest one first); its wall_seconds is the whole run.
DEMO_KPIS = (REPO / "out" / "demo" / "kpis.json", REPO / "docs" / "demo" / "kpis.json")
SUMMER = ("2017-06-01", "2017-08-31")


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def _run(cmd: list[str]) -> tuple[str, float]:
    """Run a benchmark, passing its output through as it comes (progress); return the output and the seconds."""
    print("$", " ".join(cmd), flush=True)
    t = time.monotonic()
    lines: list[str] = []
    with subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, text=True, bufsize=1) as proc:
        assert proc.stdout is not None
        for line in proc.stdout:
            print(line, end="", flush=True)
            lines.append(line)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} exited with {proc.returncode}")
    return "".join(lines), time.monotonic() - t


def parse_ingest(text: str) -> dict[str, dict[str, float]]:
    """Read benchmarks.ingest_bench's closing table: ``backend  insert/s  re-post/s`` (medians)."""
    out: dict[str, dict[str, float]] = {}
    for line in text.splitlines():
        m = re.match(r"^(sqlite|postgres)\s+([\d,]+)\s+([\d,]+)\s*$", line.strip())
        if m:
            out[m.group(1)] = {"insert_per_s": float(m.group(2).replace(",", "")),
                               "unchanged_per_s": float(m.group(3).replace(",", ""))}
    return out


def measure(args: argparse.Namespace) -> dict[str, Any]:
    py = sys.executable
    results: dict[str, Any] = {
        "measured_at": datetime.now(UTC).isoformat(timespec="seconds"),
        "quick": bool(args.quick),
        "machine": {"cores": os.cpu_count()},
        "load_average": {},
    }

    def step(name: str) -> None:
        results["load_average"][name] = _load()

    with tempfile.TemporaryDirectory() as tmp:
        summer = Path(tmp) / "summer"
        step("energyplus_before")
        _, secs = _run([py, "-m", "simulator_bridge.cli", "run", "--controller", "baseline", "--out", str(summer),
                        "--quiet"])
        results["energyplus_summer_baseline_process_s"] = round(secs, 2)
        kpis = json.loads((summer / "kpis.json").read_text())
        results["energyplus_summer_baseline_eplus_s"] = kpis.get("eplus_run_wall_time_s")
        step("ingest_before")
        ingest, _ = _run([py, "-m", "benchmarks.ingest_bench", "--runs", "3" if args.quick else "5"])
        results["ingest_output"] = ingest.strip().splitlines()[-3:]
        results["ingest"] = parse_ingest(ingest)
        step("decision_before")
        dec_json = Path(tmp) / "decision.json"
        _run([py, "-m", "benchmarks.decision_bench", "--requests", "100" if args.quick else "300",
              "--json", str(dec_json)])
        results["decision_latency"] = json.loads(dec_json.read_text())
        step("training_before")
        train_json = Path(tmp) / "train.json"
        _run([py, "benchmarks/train_bench.py", "--readings", str(summer / "readings.csv"), "--policy",
              "--json", str(train_json)] + (["--days", "14"] if args.quick else []))
        results["training"] = json.loads(train_json.read_text())
        step("fleet_before")
        fleet_json = Path(tmp) / "fleet.json"
        _run([py, "-m", "benchmarks.fleet_bench", "--json", str(fleet_json)] + (["--quick"] if args.quick else []))
        results["fleet"] = json.loads(fleet_json.read_text())
        step("end")
    return results


# --- the README table --------------------------------------------------------------------------------


def demo_wall(paths: tuple[Path, ...] = DEMO_KPIS) -> tuple[float, str, int] | None:
    """Return (wall seconds, path, training runs) of the newest full-summer closed-loop demo run on record, if any."""
    for path in paths:
        try:
            kpis = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        cfg = kpis.get("config", {})
        if (cfg.get("start"), cfg.get("end")) == SUMMER and isinstance(kpis.get("wall_seconds"), int | float):
            where = str(path.relative_to(REPO) if path.is_relative_to(REPO) else path)
            return float(kpis["wall_seconds"]), where, len(kpis.get("training_runs", []))
    return None


def demo_optimality(paths: tuple[Path, ...] = DEMO_KPIS) -> dict[str, Any] | None:
    """The control law's optimality gap against the exact MPC over the newest demo's versions (medians of
    each version's ratio median and p90, and of the LP's solve time median and p99), if on record."""
    for path in paths:
        try:
            kpis = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        gaps = [v["optimality_gap"] for v in kpis.get("models", {}).get("versions", [])
                if isinstance(v, dict) and (v.get("optimality_gap") or {}).get("ratio_median") is not None]
        if gaps:
            import statistics

            def med(key: str, gaps: list[dict[str, Any]] = gaps) -> float:
                return float(statistics.median(float(g[key]) for g in gaps))

            where = str(path.relative_to(REPO) if path.is_relative_to(REPO) else path)
            return {"versions": len(gaps), "ratio_median": med("ratio_median"), "ratio_p90": med("ratio_p90"),
                    "solve_ms_median": med("solve_ms_median"), "solve_ms_p99": med("solve_ms_p99"), "from": where}
    return None


def _fmt(x: Any, digits: int = 1) -> str:
    if x is None:
        return "n/a"
    if isinstance(x, int | float) and abs(x) >= 1000:
        return f"{x:,.0f}"
    return f"{x:.{digits}f}" if isinstance(x, float) else str(x)


def _decision_extra(r: dict[str, Any]) -> str:
    """The server's own mean time, fallback count and load average a decision_bench row carries (newer runs)."""
    extra = ""
    if r.get("server_decision_mean_ms") is not None:
        extra += f"; server {r['server_decision_mean_ms']} ms mean"
    if r.get("httpx_decision_p50_ms") is not None:
        extra += f"; through httpx {r['httpx_decision_p50_ms']} / {r['httpx_decision_p99_ms']}"
    if r.get("fallbacks") is not None:
        extra += f"; {r['fallbacks']} of {r.get('requests', '?')} fallback"
    if r.get("load_avg_1m") is not None:
        extra += f"; load {r['load_avg_1m']}"
    return extra


def render(results: dict[str, Any], demo: tuple[float, str, int] | None) -> str:
    """Return the Markdown of the benchmark table (what goes between the README markers)."""
    la = results.get("load_average", {})
    lines = [
        f"Measured {results.get('measured_at', '?')} on this {results.get('machine', {}).get('cores', '?')}-core "
        f"machine{' (--quick)' if results.get('quick') else ''}; load average (1 min) before each benchmark: "
        + ", ".join(f"{k.removesuffix('_before')} {v[0]}" for k, v in la.items()) + ". "
        "Regenerated by `make bench` (`benchmarks/results.json`)."
        + (f" Decision latency: {results['decision_latency_note']}." if results.get("decision_latency_note") else "")
        + (f" Ingestion: {results['ingest_note']}." if results.get("ingest_note") else "")
        + (f" Fleet: {results['fleet_note']}." if results.get("fleet_note") else "")
        + (f" Closed loop: {results['demo_note']}." if results.get("demo_note") else ""),
        "",
        "| benchmark | figure | value |",
        "| --- | --- | --- |",
    ]
    row = lines.append
    for backend, label in (("sqlite", "SQLite"), ("postgres", "Postgres")):
        ing = results.get("ingest", {}).get(backend)
        if ing:
            row(f"| ingestion, HTTP, 1000-row batches | {label}: new / re-posted readings/s | "
                f"{_fmt(ing['insert_per_s'])} / {_fmt(ing['unchanged_per_s'])} |")
    for backend, label in (("sqlite", "SQLite"), ("postgres", "Postgres")):
        dec = results.get("decision_latency", {}).get(backend)
        for clients in (1, 16):
            r = (dec or {}).get(f"{clients}_clients")
            if r:
                row(f"| decision latency, {clients} client{'s' if clients > 1 else ''} | {label}: p50 / p99 ms "
                    f"(x /healthz p50) | {_fmt(r['decision_p50_ms'])} / {_fmt(r['decision_p99_ms'])} "
                    f"(x{_fmt(r['ratio_p50'])}{_decision_extra(r)}) |")
        m = (dec or {}).get("mpc_1_client")
        if m:
            row(f"| decision latency, 1 client, building in 'mpc' mode (exact MPC: free response + LP) | {label}: "
                f"p50 / p99 ms | {_fmt(m['decision_p50_ms'])} / {_fmt(m['decision_p99_ms'])} "
                f"({m['fallbacks']} fallbacks of {m['requests']}) |")
    for r in results.get("training", {}).get("rows", []):
        what = f"{r['days']} days: {'ModNN' if r['kind'] == 'modnn' else r['kind'].upper()} s ({r['epochs']} epochs)"
        value = _fmt(r["seconds"])
        if r.get("policy_seconds") is not None:
            what += " / control law s"
            value += f" / {_fmt(r['policy_seconds'])}"
        row(f"| training, EnergyPlus Denver summer, default settings, 1 thread | {what} | {value} |")
    eplus = results.get("energyplus_summer_baseline_process_s")
    if eplus is not None:
        inner = results.get("energyplus_summer_baseline_eplus_s")
        row(f"| EnergyPlus summer alone (bridge, baseline, 8832 steps) | whole process s (EnergyPlus run s) | "
            f"{_fmt(eplus)} ({_fmt(inner)}) |")
    if demo is not None and eplus:
        row(f"| closed-loop summer through the service (`make demo`) | wall s (x EnergyPlus alone) | "
            f"{_fmt(demo[0])} (x{demo[0] / eplus:.0f}; the whole demo, its {demo[2]} training runs included; "
            f"from {demo[1]}) |")
    else:
        row("| closed-loop summer through the service (`make demo`) | wall s | not measured |")
    gap = demo_optimality()
    if gap is not None:
        row(f"| control law vs exact MPC on the frozen model (`make demo`, {gap['versions']} versions, test days) | "
            f"objective ratio median / p90 (1 = optimal) | {_fmt(gap['ratio_median'], 2)} / {_fmt(gap['ratio_p90'], 2)} "
            f"(medians over the versions; from {gap['from']}) |")
        row(f"| exact MPC's linear program (HiGHS, 96 steps) | solve ms median / p99 | {_fmt(gap['solve_ms_median'])} / "
            f"{_fmt(gap['solve_ms_p99'])} (during the demo's training runs) |")
    fleet = results.get("fleet")
    if fleet:
        c, lat, tr = fleet["config"], fleet["decision_latency_ms"], fleet["training_runs"]
        head = f"fleet, {c['houses']} houses (below)"
        row(f"| {head} | decisions/s over the wall time | {_fmt(fleet['decisions_per_s'])} "
            f"({fleet['decisions']} decisions in {_fmt(fleet['wall_s'])} s) |")
        row(f"| {head} | decision latency p50 / p99 / slowest ms | {_fmt(lat['p50'])} / {_fmt(lat['p99'])} / "
            f"{_fmt(lat['max'])} |")
        other = fleet.get("other_requests_ms", {})
        if other.get("readings"):
            parts = [f"{k} {v['p50']} / {v['p99']}" for k, v in other.items()]
            row(f"| {head} | readings (1 row) / forecast (96 points) POST p50 / p99 ms | {', '.join(parts)} |")
        src = ", ".join(f"{k} {v}" for k, v in sorted(fleet["decisions_by_source"].items()))
        reasons = ", ".join(f"{k} {v}" for k, v in sorted(fleet["decisions_by_reason"].items()) if k != "policy")
        row(f"| {head} | decisions by source (fallback reasons) | {src} ({reasons}) |")
        statuses = ", ".join(f"{v} {k}" for k, v in sorted(tr["by_status"].items()))
        row(f"| {head} | training runs per building (overlapping) | {tr['per_building']['min']}-"
            f"{tr['per_building']['max']}: {tr['runs']} runs, {statuses} ({tr['overlapping_pairs']} overlapping; "
            f"at most {tr['max_active_per_building_seen']} active per building seen) |")
        if tr.get("duration_s"):
            row(f"| {head} | run duration p50 / max s (queue wait p50 / max s) | {_fmt(tr['duration_s']['p50'])} / "
                f"{_fmt(tr['duration_s']['max'])} ({_fmt(tr['queue_wait_s']['p50'])} / {_fmt(tr['queue_wait_s']['max'])}) |")
        per_year = fleet.get("storage", {}).get("per_building_year_mib")
        if per_year:
            row(f"| {head} | Postgres MiB per building-year (tables with indexes) | "
                f"{', '.join(f'{k} {v}' for k, v in per_year.items())} |")
        row(f"| {head} | wall s (load average at the end) | {_fmt(fleet['wall_s'])} "
            f"({fleet.get('load_average_at_end', ['?'])[0]}) |")
        lines += ["", f"Fleet: {c['houses']} EnergyPlus houses x {c['days']} days ({c['period']}; "
                  f"{', '.join(c['climates'])}; seeds 0-{c['houses'] - 1}), {c['replicas']} `modnn serve` replicas and "
                  f"{c['workers']} `modnn scheduler` workers on one Postgres, {c['concurrency']} houses simulated at a "
                  f"time, houses alternating between the replicas; first training after {c['first_training_days']} "
                  f"days, then every {c['retrain_every_days']}, 3 + 3 epochs and an open gate; each house waits for "
                  "its runs (`benchmarks/fleet_bench.py`)."]
    return "\n".join(lines)


def update_readme(path: Path, table: str) -> bool:
    """Replace the text between the bench markers of ``path``; False (and nothing written) if they are missing."""
    text = path.read_text(encoding="utf-8")
    start, end = text.find(START_MARK), text.find(END_MARK)
    if start < 0 or end < start:
        return False
    new = text[: start + len(START_MARK)] + "\n" + table + "\n" + text[end:]
    if new != text:
        path.write_text(new, encoding="utf-8")
    return True


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="benchmarks/results.json")
    ap.add_argument("--quick", action="store_true", help="fewer runs and requests, 14 days of training, 4 houses")
    ap.add_argument("--readme", default=str(REPO / "docs" / "benchmarks.md"), help="the page with the bench markers")
    ap.add_argument("--no-readme", action="store_true", help="do not touch the README")
    ap.add_argument("--render-only", action="store_true", help="render --out into the README; measure nothing")
    args = ap.parse_args(argv)
    if args.render_only:
        results = json.loads(Path(args.out).read_text())
    else:
        results = measure(args)
        Path(args.out).write_text(json.dumps(results, indent=2) + "\n")
        print(f"wrote {args.out}")
    table = render(results, demo_wall())
    print(table)
    if not args.no_readme:
        if update_readme(Path(args.readme), table):
            print(f"updated the table in {args.readme}")
        else:
            print(f"{args.readme} has no {START_MARK} ... {END_MARK} markers: table not written", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
