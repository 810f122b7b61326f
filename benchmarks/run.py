"""`make bench`: run the benchmark suite on this machine, write its numbers to one JSON file and each benchmark's table in docs/benchmarks.md.

    python -m benchmarks.run --out benchmarks/results.json [--quick] [--readme docs/benchmarks.md | --no-readme]
    python -m benchmarks.run --render-only        # re-render the tables from an existing results JSON

Runs, each as its own process so one cannot disturb another's memory or threads:
- ingestion readings/s through HTTP, SQLite and Postgres (benchmarks.ingest_bench);
- decision latency p50/p99 at 1 and 16 clients with the ratio to /healthz (benchmarks.decision_bench);
- ModNN, LSTM and control-law training time on 14/30/60 days of the EnergyPlus summer
  (benchmarks/train_bench.py --policy);
- the EnergyPlus summer alone (baseline controller in the bridge), the reference for the
  closed loop's wall time (`modnn demo` reports its own in kpis.json: `wall_seconds`);
- the fleet: 20 houses through two API replicas and two training workers on one Postgres
  (benchmarks.fleet_bench; --quick: 4 houses).
The time each one starts and the load average before it are recorded in the JSON. Each benchmark's
block (the day it was measured, the cores, its table) goes into docs/benchmarks.md between
``<!-- bench:NAME:start -->`` and ``<!-- bench:NAME:end -->`` (NAME in ``BLOCKS``); nothing else of
the page is touched.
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
# The demo's committed record of a closed-loop run (out/demo/ holds a local run until it is copied there,
# so the page always renders from what the repository holds); its wall_seconds is the whole run.
DEMO_KPIS = (REPO / "docs" / "demo" / "kpis.json",)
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
        "measured_at_by_benchmark": {},
    }

    def step(name: str) -> None:
        results["load_average"][name] = _load()
        bench = name.removesuffix("_before")
        if bench != "end":
            results["measured_at_by_benchmark"][bench] = datetime.now(UTC).isoformat(timespec="seconds")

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


# --- the page's blocks --------------------------------------------------------------------------------


def demo_wall(paths: tuple[Path, ...] = DEMO_KPIS) -> tuple[float, str, int] | None:
    """Return (wall seconds, path, training runs that ran) of the newest full-summer closed-loop demo run on
    record, if any (a run the data trigger queued as the demo ended did not run)."""
    for path in paths:
        try:
            kpis = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        cfg = kpis.get("config", {})
        if (cfg.get("start"), cfg.get("end")) == SUMMER and isinstance(kpis.get("wall_seconds"), int | float):
            where = str(path.relative_to(REPO) if path.is_relative_to(REPO) else path)
            ran = [r for r in kpis.get("training_runs", []) if r.get("status") in ("succeeded", "failed")]
            return float(kpis["wall_seconds"]), where, len(ran)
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


def _measured(results: dict[str, Any], name: str) -> str:
    """The machine line of one benchmark's block: the day it was measured and the cores."""
    at = (results.get("measured_at_by_benchmark") or {}).get(name) or results.get("measured_at") or "?"
    cores = results.get("machine", {}).get("cores", "?")
    quick = " with `--quick`" if results.get("quick") else ""
    return (f"Measured {str(at)[:10]} on a {cores}-core machine{quick} "
            "(`benchmarks/results.json`, regenerated by `make bench`).")


def _table(header: tuple[str, ...], rows: list[tuple[Any, ...]]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "| " + " | ".join("---" for _ in header) + " |",
            *("| " + " | ".join(str(c) for c in r) + " |" for r in rows)]


BACKENDS = (("sqlite", "SQLite"), ("postgres", "Postgres"))


def _ingest(results: dict[str, Any]) -> list[str] | None:
    rows = [(label, _fmt(ing["insert_per_s"]), _fmt(ing["unchanged_per_s"]))
            for backend, label in BACKENDS if (ing := results.get("ingest", {}).get(backend))]
    return _table(("backend", "new readings/s", "re-posted (unchanged) readings/s"), rows) if rows else None


def _decision(results: dict[str, Any]) -> list[str] | None:
    rows = []
    for backend, label in BACKENDS:
        dec = results.get("decision_latency", {}).get(backend) or {}
        for key, clients in (("1_clients", "1"), ("16_clients", "16"), ("mpc_1_client", "1, mode mpc")):
            r = dec.get(key)
            if not r:
                continue
            server = r.get("server_decision_mean_ms")
            httpx = (f"{_fmt(r['httpx_decision_p50_ms'], 2)} / {_fmt(r['httpx_decision_p99_ms'], 2)}"
                     if r.get("httpx_decision_p50_ms") is not None else "n/a")
            rows.append((label, clients, f"{_fmt(r['decision_p50_ms'], 2)} / {_fmt(r['decision_p99_ms'], 2)}",
                         _fmt(r.get("healthz_p50_ms"), 2), _fmt(r.get("ratio_p50")),
                         _fmt(server, 2), httpx, f"{r.get('fallbacks', '?')} / {r.get('requests', '?')}"))
    header = ("backend", "clients", "decision p50 / p99 ms", "/healthz p50 ms", "ratio p50",
              "server mean ms", "through httpx: p50 / p99 ms", "fallbacks / decisions")
    return _table(header, rows) if rows else None


def _training(results: dict[str, Any]) -> list[str] | None:
    rows = [(r["days"], "ModNN" if r["kind"] == "modnn" else r["kind"].upper(), _fmt(r["seconds"]), r["epochs"],
             _fmt(r.get("mae_c"), 3), f"{_fmt(r.get('trv_plus_ch'), 2)} / {_fmt(r.get('trv_minus_ch'), 2)}",
             _fmt(r.get("mmd"), 3), _fmt(r.get("policy_seconds")) if r.get("policy_seconds") is not None else "")
            for r in results.get("training", {}).get("rows", [])]
    header = ("days", "kind", "seconds", "epochs", "MAE degC", "TRV+ / TRV- degC*h", "MMD", "control law s")
    return _table(header, rows) if rows else None


def _energyplus(results: dict[str, Any], demo_paths: tuple[Path, ...]) -> list[str] | None:
    eplus = results.get("energyplus_summer_baseline_process_s")
    if eplus is None:
        return None
    rows = [("EnergyPlus summer alone (bridge, baseline, 8832 steps): whole process s (EnergyPlus run s)",
             f"{_fmt(eplus)} ({_fmt(results.get('energyplus_summer_baseline_eplus_s'))})")]
    demo = demo_wall(demo_paths)
    if demo is not None and eplus:
        rows.append(("closed-loop summer through the service (`make demo`): wall s (x EnergyPlus alone)",
                     f"{_fmt(demo[0])} (x{demo[0] / eplus:.0f}; the whole demo, its {demo[2]} training runs "
                     f"included; from {demo[1]})"))
    else:
        rows.append(("closed-loop summer through the service (`make demo`): wall s", "not measured"))
    gap = demo_optimality(demo_paths)
    if gap is not None:
        rows.append((f"control law against the exact MPC on the frozen model (`make demo`, {gap['versions']} "
                     "versions, test days): objective ratio median / p90 (1 = optimal)",
                     f"{_fmt(gap['ratio_median'], 2)} / {_fmt(gap['ratio_p90'], 2)} (medians over the versions; "
                     f"from {gap['from']})"))
        rows.append(("exact MPC's linear program (HiGHS, 96 steps): solve ms median / p99",
                     f"{_fmt(gap['solve_ms_median'])} / {_fmt(gap['solve_ms_p99'])} (during the demo's training runs)"))
    return _table(("figure", "value"), rows)


def _fleet(results: dict[str, Any]) -> list[str] | None:
    fleet = results.get("fleet")
    if not fleet:
        return None
    c, lat, tr = fleet["config"], fleet["decision_latency_ms"], fleet["training_runs"]
    rows: list[tuple[Any, ...]] = [
        ("decisions/s over the wall time", f"{_fmt(fleet['decisions_per_s'])} ({fleet['decisions']} decisions in "
                                            f"{_fmt(fleet['wall_s'])} s)"),
        ("decision latency p50 / p99 / slowest ms", f"{_fmt(lat['p50'])} / {_fmt(lat['p99'])} / {_fmt(lat['max'])}"),
    ]
    other = fleet.get("other_requests_ms", {})
    if other.get("readings"):
        rows.append(("readings (1 row) / forecast (96 points) POST p50 / p99 ms",
                     ", ".join(f"{k} {v['p50']} / {v['p99']}" for k, v in other.items())))
    src = ", ".join(f"{k} {v}" for k, v in sorted(fleet["decisions_by_source"].items()))
    reasons = ", ".join(f"{k} {v}" for k, v in sorted(fleet["decisions_by_reason"].items()) if k != "policy")
    rows.append(("decisions by source (fallback reasons)", f"{src} ({reasons})"))
    statuses = ", ".join(f"{v} {k}" for k, v in sorted(tr["by_status"].items()))
    rows.append(("training runs per building (overlapping)",
                 f"{tr['per_building']['min']}-{tr['per_building']['max']}: {tr['runs']} runs, {statuses} "
                 f"({tr['overlapping_pairs']} overlapping; at most {tr['max_active_per_building_seen']} active per "
                 "building seen)"))
    if tr.get("duration_s"):
        rows.append(("run duration p50 / max s (queue wait p50 / max s)",
                     f"{_fmt(tr['duration_s']['p50'])} / {_fmt(tr['duration_s']['max'])} "
                     f"({_fmt(tr['queue_wait_s']['p50'])} / {_fmt(tr['queue_wait_s']['max'])})"))
    per_year = fleet.get("storage", {}).get("per_building_year_mib")
    if per_year:
        rows.append(("Postgres MiB per building-year (tables with indexes)",
                     ", ".join(f"{k} {v}" for k, v in per_year.items())))
    rows.append(("wall s", _fmt(fleet["wall_s"])))
    setup = (f"{c['houses']} EnergyPlus houses x {c['days']} days ({c['period']}; {', '.join(c['climates'])}; seeds "
             f"0-{c['houses'] - 1}), {c['replicas']} `modnn serve` replicas and {c['workers']} `modnn scheduler` "
             f"workers on one Postgres, {c['concurrency']} houses simulated at a time, houses alternating between "
             f"the replicas; first training after {c['first_training_days']} days, then every "
             f"{c['retrain_every_days']}, 3 + 3 epochs and an open gate; each house waits for its runs.")
    return [setup, "", *_table(("figure", "value"), rows)]


# The page's blocks, in its order: each is written between ``<!-- bench:NAME:start -->`` and
# ``<!-- bench:NAME:end -->`` in that benchmark's section.
BLOCKS = ("decision", "ingest", "training", "energyplus", "fleet")


def markers(name: str) -> tuple[str, str]:
    return f"<!-- bench:{name}:start -->", f"<!-- bench:{name}:end -->"


def render_blocks(results: dict[str, Any], demo_paths: tuple[Path, ...] = DEMO_KPIS) -> dict[str, str]:
    """Return each benchmark's block (the machine line and its table) by name; a benchmark absent from
    ``results`` renders as "not measured"."""
    tables = {"decision": _decision(results), "ingest": _ingest(results), "training": _training(results),
              "energyplus": _energyplus(results, demo_paths), "fleet": _fleet(results)}
    return {name: "\n".join([_measured(results, name), "", *lines]) if (lines := tables[name])
            else "Not measured in `benchmarks/results.json`."
            for name in BLOCKS}


def update_page(path: Path, blocks: dict[str, str]) -> list[str]:
    """Replace the text between each block's markers in ``path``; return the names whose markers are
    missing (those blocks are not written; the others are)."""
    text = path.read_text(encoding="utf-8")
    missing = []
    for name, body in blocks.items():
        start_mark, end_mark = markers(name)
        start, end = text.find(start_mark), text.find(end_mark)
        if start < 0 or end < start:
            missing.append(name)
            continue
        text = text[: start + len(start_mark)] + "\n" + body + "\n" + text[end:]
    if text != path.read_text(encoding="utf-8"):
        path.write_text(text, encoding="utf-8")
    return missing


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="benchmarks/results.json")
    ap.add_argument("--quick", action="store_true", help="fewer runs and requests, 14 days of training, 4 houses")
    ap.add_argument("--readme", default=str(REPO / "docs" / "benchmarks.md"), help="the page with the bench markers")
    ap.add_argument("--no-readme", action="store_true", help="do not touch the page")
    ap.add_argument("--render-only", action="store_true", help="render --out into the page; measure nothing")
    args = ap.parse_args(argv)
    if args.render_only:
        results = json.loads(Path(args.out).read_text())
    else:
        results = measure(args)
        Path(args.out).write_text(json.dumps(results, indent=2) + "\n")
        print(f"wrote {args.out}")
    blocks = render_blocks(results)
    for name, body in blocks.items():
        print(f"--- {name}\n{body}")
    if not args.no_readme:
        missing = update_page(Path(args.readme), blocks)
        if missing:
            print(f"{args.readme} lacks the markers of {', '.join(missing)}: those blocks not written", file=sys.stderr)
            return 1
        print(f"updated {len(blocks)} blocks in {args.readme}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
