"""The gate's checks beyond the recorded data (jacobian_min, trv_probe_ch): their verdicts and their time beside training.

Usage::

    python -m benchmarks.probe_bench [--weather usa_co_denver usa_il_chicago usa_nj_newark] [--days 92]
                                     [--kinds lstm modnn] [--seeds 0] [--repeats 5] [--readings CSV ...]
                                     [--save DIR] [--json out.json]

For each climate it simulates the EnergyPlus summer (June 1 - Aug 31, the bridge's baseline on-off,
occupancy seed 0), or reads ``--readings`` CSVs instead, keeps the first ``--days`` days, trains each
kind with the default TrainConfig (one torch thread; u searched up to the air system's cooling at full
airflow, as the training worker sets it from a building: ``--airflow-max``, ``--supply-temp``,
``--unoccupied-upper``, a new building's defaults; ``--recorded-bounds`` for the recorded cooling
only) and then runs the two checks ``--repeats`` times
on the trained model (asserting the same values each time: they are seeded). Prints a markdown table:
the epoch loop's wall seconds and the checks' median wall seconds and share of it; the CPU seconds of
the whole training (train_and_evaluate, one thread: its share is the one a loaded machine does not
blur) and of the checks; the values; and two
verdicts without a champion: the physics checks alone (TRV+, TRV-, jacobian_min, trv_probe_ch) and
the whole gate (with MMD and MAE).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from service.ml import metrics as M
from service.ml import probes as P
from service.ml.data import ReadingsFrame, load_readings_csv, make_windows
from service.ml.gate import evaluate_gate
from service.ml.train import TrainConfig, TrainedModel, actuator_cooling_w, prepare, train_and_evaluate

PHYSICS = ("trv_plus_ch", "trv_minus_ch", "jacobian_min", "trv_probe_ch")


def simulate_summer(weather: str, out: Path) -> Path:
    """Run the bridge's baseline summer of ``weather`` into ``out``; return the readings CSV."""
    cmd = [sys.executable, "-c", "from simulator_bridge.cli import main; raise SystemExit(main())", "run",
           "--controller", "baseline", "--out", str(out), "--start", "2017-06-01", "--end", "2017-08-31",
           "--seed", "0", "--weather", weather, "--quiet"]
    subprocess.run(cmd, check=True, capture_output=True, text=True, timeout=900)
    return out / "readings.csv"


def first_days(frame: ReadingsFrame, days: int) -> ReadingsFrame:
    d = frame.local_day()
    return frame.slice(0, int(np.searchsorted(d, d[0] + days, side="left")))


def time_checks(tm: TrainedModel, frame: ReadingsFrame, repeats: int) -> tuple[float, float, dict[str, float]]:
    """Median wall and CPU seconds of the two checks on ``tm`` (as service.ml.train.evaluate runs them), and
    their values."""
    cfg = tm.config
    prep = prepare(frame, cfg)
    mc = cfg.model
    w = make_windows(prep.features, prep.test_t0, mc.history_steps, mc.horizon_steps)
    m64 = M.as_float64(tm.model)
    seconds, cpu, values = [], [], None
    for _ in range(repeats):
        t0, c0 = time.monotonic(), time.process_time()
        bounds = P.ProbeBounds.fit(prep.features, slice(0, prep.split.val_start), prep.scalers,
                                   cfg.actuator_max_cooling_w)
        v = P.jacobian_search(tm.model, w, bounds, prep.scalers, cfg.seed, windows=cfg.jacobian_windows,
                              steps=cfg.jacobian_steps)
        v.update(P.trv_probe(m64, w, bounds, prep.scalers, cfg.seed, windows=cfg.probe_windows))
        seconds.append(time.monotonic() - t0)
        cpu.append(time.process_time() - c0)
        assert values is None or v == values, f"the checks are not reproducible: {values} vs {v}"
        values = v
    assert values is not None
    return statistics.median(seconds), statistics.median(cpu), values


def prep_cooling_w(tm: TrainedModel) -> float:
    """The largest cooling (W) the checks searched: the actuator's, or the recorded if more."""
    return max(tm.scalers.max_cooling_w, tm.config.actuator_max_cooling_w or 0.0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weather", nargs="+", default=["usa_co_denver", "usa_il_chicago", "usa_nj_newark"])
    ap.add_argument("--readings", nargs="+", help="readings CSVs instead of simulated summers")
    ap.add_argument("--days", type=int, default=92, help="first N days of each summer")
    ap.add_argument("--kinds", nargs="+", default=["lstm", "modnn"])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0], help="training seeds (TrainConfig.seed)")
    ap.add_argument("--save", help="write each trained model's checkpoint into this directory")
    ap.add_argument("--repeats", type=int, default=5, help="runs of the checks per trained model (median)")
    ap.add_argument("--json", help="write the rows as JSON here")
    ap.add_argument("--airflow-max", type=float, default=0.16,
                    help="the air system's largest airflow, m3/s (a new building's default; the bridge's house)")
    ap.add_argument("--supply-temp", type=float, default=13.0, help="supply air temperature, degC")
    ap.add_argument("--unoccupied-upper", type=float, default=32.0, help="the comfort band's unoccupied bound, degC")
    ap.add_argument("--max-epochs", type=int, help="TrainConfig.max_epochs (default: the TrainConfig's)")
    ap.add_argument("--recorded-bounds", action="store_true",
                    help="search u only within the recorded cooling (the checks before the actuator's bound)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        if args.readings:
            sources = [(Path(p).parent.name or Path(p).stem, Path(p)) for p in args.readings]
        else:
            sources = [(w, simulate_summer(w, Path(tmp) / w)) for w in args.weather]
        rows = []
        for name, path in sources:
            frame = first_days(load_readings_csv(path), args.days)
            for kind, seed in ((k, s) for k in args.kinds for s in args.seeds):
                c0 = time.process_time()
                cfg = TrainConfig(seed=seed)
                if args.max_epochs:
                    cfg = dataclasses.replace(cfg, max_epochs=args.max_epochs)
                if not args.recorded_bounds:  # as the training worker sets it from the building
                    cfg = dataclasses.replace(cfg, actuator_max_cooling_w=actuator_cooling_w(
                        frame, cfg, airflow_max_m3s=args.airflow_max, supply_temp_c=args.supply_temp,
                        upper_c=args.unoccupied_upper))
                tm = train_and_evaluate(frame, kind, cfg)
                train_cpu = time.process_time() - c0
                if args.save:
                    Path(args.save).mkdir(parents=True, exist_ok=True)
                    (Path(args.save) / f"{name}-{args.days}d-{kind}-{seed}.pt").write_bytes(tm.to_bytes())
                checks_s, checks_cpu, values = time_checks(tm, frame, args.repeats)
                m = tm.metrics
                assert all(values[k] == m[k] for k in ("jacobian_min", "trv_probe_ch")), "training's values differ"
                gate = evaluate_gate(m)
                failed = [c.name for c in gate.checks if not c.passed]
                row = {"source": name, "days": args.days, "kind": kind, "seed": seed,
                       "fit_s": round(m["fit_seconds"], 1),
                       "epochs": int(m["epochs"]), "checks_s": round(checks_s, 2),
                       "checks_pct_of_fit": round(100 * checks_s / m["fit_seconds"], 1),
                       "train_cpu_s": round(train_cpu, 1), "checks_cpu_s": round(checks_cpu, 2),
                       "checks_pct_of_train_cpu": round(100 * checks_cpu / train_cpu, 1),
                       "jacobian_min": round(m["jacobian_min"], 4), "lag": int(m["jacobian_min_lag_steps"]),
                       "trv_probe_ch": round(m["trv_probe_ch"], 2), "trv_plus_ch": round(m["trv_plus_ch"], 2),
                       "trv_minus_ch": round(m["trv_minus_ch"], 2), "mmd": round(m["mmd"], 3),
                       "mae_c": round(m["mae_c"], 3),
                       "physics": "rejected" if any(f in PHYSICS for f in failed) else "passed",
                       "gate": "passed" if gate.passed else "rejected (" + ", ".join(failed) + ")"}
                row["u_bound_w"] = round(prep_cooling_w(tm), 0)
                rows.append(row)
                print(json.dumps(row), file=sys.stderr, flush=True)
    cols = list(rows[0]) if rows else []
    print(f"\nChecks beyond the recorded data, {args.repeats} runs each, 1 torch thread\n")
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for r in rows:
        print("| " + " | ".join(str(r[c]) for c in cols) + " |")
    if rows:
        print(f"\nmedian checks {statistics.median(r['checks_s'] for r in rows):.2f} s wall "
              f"({statistics.median(r['checks_pct_of_fit'] for r in rows):.1f} % of the epoch loop), "
              f"{statistics.median(r['checks_cpu_s'] for r in rows):.2f} s CPU "
              f"({statistics.median(r['checks_pct_of_train_cpu'] for r in rows):.1f} % of the training's CPU)")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
