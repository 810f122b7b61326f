"""Training-time benchmark: ModNN and LSTM (and the control-law policy) on 14, 30 and 60 days.

Usage::

    python benchmarks/train_bench.py --readings readings.csv [--days 14 30 60] [--json out.json]

Without ``--readings`` it uses the RC fake building of the tests. Each run
trains with the default TrainConfig on the first N days (time split inside
them) and reports wall seconds (training + evaluation), epochs and the
test metrics; ``--policy`` also trains the control law on the frozen ModNN.
Prints a markdown table. Target: 60 days under 90 s on 2 cores.

``--summer`` trains the versions of a summer instead (as the data trigger does: the first after
``--days[0]`` days, then every ``--every`` days, the last ``--fixed-test-days`` days held out of all
of them), fresh and warm-started from the previous version of the same chain, and reports per
version the epochs, CPU seconds, the gate's MAE / MMD on its own test days and the MAE on the one
fixed test window (the held-out days)::

    python benchmarks/train_bench.py --readings out/den/readings.csv --summer --days 14 --every 14
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from service.ml.data import ReadingsFrame, load_readings_csv, window_starts  # noqa: E402
from service.ml.metrics import accuracy  # noqa: E402
from service.ml.train import TrainConfig, TrainedModel, train_and_evaluate  # noqa: E402


def first_days(frame: ReadingsFrame, days: int) -> ReadingsFrame:
    """Return the rows of the first ``days`` local days."""
    d = frame.local_day()
    return frame.slice(0, int(np.searchsorted(d, d[0] + days, side="left")))


def fixed_window_mae(tm: TrainedModel, frame: ReadingsFrame, start_row: int) -> float:
    """MAE (degC, 96 steps ahead) of ``tm`` on every window of ``frame`` from ``start_row`` on."""
    mc = tm.model_config
    rows = window_starts(frame, mc.history_steps, mc.horizon_steps, start_row, len(frame), 1)
    w = tm.windows(frame, rows)
    return accuracy(tm.predict_windows(w), tm.scalers.t_inv(w.target))["mae_c"]


def summer(frame: ReadingsFrame, first: int, every: int, fixed_days: int, cfg: TrainConfig,
           policy: bool, modes: tuple[str, ...] = ("warm", "fresh"), policy_overrides: dict | None = None,
           label: str = "", first_version: tuple | None = None) -> list[dict]:
    """The versions of a summer, fresh and warm-started (module docstring).

    Per version: the ModNN's training and evaluation (CPU and wall s), the gate as the worker runs it
    (default thresholds, the chain's previous version as the champion), and with ``policy`` the control
    law (CPU and wall s) and the optimality gap against the exact MPC (the worker's evaluation).
    ``first_version``: a list that keeps the first (fresh) version's (model, policy, row) across calls,
    so chains that differ only in their fine-tune settings share it.
    """
    from service.domain.training_worker import champion_mae_c
    from service.ml.gate import evaluate_gate

    d = frame.local_day()
    n_days = int(d[-1] - d[0]) + 1
    fixed_start = int(np.searchsorted(d, d[0] + n_days - fixed_days, side="left"))
    rows: list[dict] = []
    for mode in modes:
        prev, prev_policy = None, None
        for days in range(first, n_days - fixed_days + 1, every):
            sub = first_days(frame, days)
            if first_version and days == first:
                prev, prev_policy, row = first_version[0]
                rows.append({**row, "label": label, "mode": mode})
                continue
            c0, w0 = time.process_time(), time.monotonic()
            tm = train_and_evaluate(sub, "modnn", dataclasses.replace(cfg, warm_start=mode == "warm"),
                                    init=prev if mode == "warm" else None)
            cpu, wall = time.process_time() - c0, time.monotonic() - w0
            m = tm.metrics
            champ = champion_mae_c(prev, tm, sub) if prev is not None else None
            gate = evaluate_gate(m, champion_mae=champ)
            row = {"label": label, "mode": mode, "days": days, "epochs": int(m["epochs"]),
                   "steps": int(m.get("steps", 0)), "cpu_s": round(cpu, 1), "wall_s": round(wall, 1),
                   "fit_cpu_s": round(m.get("fit_cpu_seconds", float("nan")), 1),
                   "mae_c": round(m["mae_c"], 3), "mmd": round(m["mmd"], 3),
                   "trv_ch": round(m["trv_plus_ch"] + m["trv_minus_ch"], 3),
                   "fixed_mae_c": round(fixed_window_mae(tm, frame, fixed_start), 3),
                   "champion_mae_c": None if champ is None else round(champ, 3),
                   "gate": "passed" if gate.passed else "failed: " + ", ".join(
                       c.name for c in gate.checks if not c.passed)}
            if policy:
                from service.control.mpc import MpcWeights
                from service.ml.mpc_planner import optimality_gap
                from service.ml.policy import PolicyConfig, train_policy

                c1, w1 = time.process_time(), time.monotonic()
                tp = train_policy(tm, sub, PolicyConfig(max_train_seconds=1e9, **(policy_overrides or {})),
                                  init=prev_policy if mode == "warm" else None)
                row["policy_cpu_s"] = round(time.process_time() - c1, 1)
                row["policy_wall_s"] = round(time.monotonic() - w1, 1)
                row["policy_epochs"] = len(tp.history)
                ev = tp.evaluation
                row["policy_eval_days"] = ev.get("days")
                row["policy_cost"] = round(ev["policy"]["cost"], 2)
                row["policy_violation_ch"] = round(ev["policy"]["violation_occupied_ch"], 2)
                # the worker's weights for a default building (service.domain.buildings defaults)
                c2 = time.process_time()
                gap = optimality_gap(tp, sub, MpcWeights(comfort_weight=50.0, demand_weight=0.0,
                                                         comfort_margin_c=0.3, cop=tp.config.cop))
                row["gap_cpu_s"] = round(time.process_time() - c2, 2)
                row["gap_windows"] = gap.get("windows")
                row["gap_ratio_median"] = None if gap.get("ratio_median") is None else round(gap["ratio_median"], 3)
                small = optimality_gap(tp, sub, MpcWeights(comfort_weight=50.0, demand_weight=0.0,
                                                           comfort_margin_c=0.3, cop=tp.config.cop), max_windows=32)
                row["gap32_ratio_median"] = (None if small.get("ratio_median") is None
                                             else round(small["ratio_median"], 3))
                row["policy_seconds"] = ev.get("seconds")
                prev_policy = tp
            prev = tm
            if first_version is not None and days == first and not first_version:
                first_version.append((tm, prev_policy, row))
            rows.append(row)
            print(json.dumps(row), file=sys.stderr, flush=True)
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--readings", help="readings CSV (default: the RC fake of tests/ml)")
    ap.add_argument("--days", type=int, nargs="+", default=[14, 30, 60])
    ap.add_argument("--kinds", nargs="+", default=["modnn", "lstm"])
    ap.add_argument("--policy", action="store_true", help="also train the control-law policy on the ModNN")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (the trainer's default is 1)")
    ap.add_argument("--json", help="write the rows as JSON here")
    ap.add_argument("--summer", action="store_true", help="the versions of a summer, fresh and warm-started")
    ap.add_argument("--every", type=int, default=7, help="--summer: days between versions")
    ap.add_argument("--fixed-test-days", type=int, default=7, help="--summer: days held out of every version")
    ap.add_argument("--modes", nargs="+", default=["warm", "fresh"], choices=["warm", "fresh"],
                    help="--summer: the chains to train (default both)")
    ap.add_argument("--config", default="{}", help="--summer: TrainConfig fields as JSON, on top of the defaults")
    ap.add_argument("--policy-config", default="{}", help="--summer: PolicyConfig fields as JSON")
    ap.add_argument("--label", default="", help="--summer: a label for the rows (e.g. the setting compared)")
    ap.add_argument("--variants", default=None,
                    help='--summer: JSON list of {"label", "config", "policy_config"}: one warm chain each on top of '
                    "--config / --policy-config, all from the same first (fresh) version")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.readings:
        frame = load_readings_csv(args.readings)
        source = Path(args.readings).name
    else:
        from tests.ml.rc_fake import simulate

        frame = simulate(days=max(args.days), seed=0)
        source = "RC fake"
    if args.summer:
        base, base_policy = {"num_threads": args.threads, **json.loads(args.config)}, json.loads(args.policy_config)
        if args.variants:
            rows, shared = [], []
            for v in json.loads(args.variants):
                cfg = TrainConfig.from_dict({**base, **v.get("config", {})})
                rows += summer(frame, args.days[0], args.every, args.fixed_test_days, cfg, args.policy, ("warm",),
                               {**base_policy, **v.get("policy_config", {})}, v.get("label", ""), shared)
        else:
            rows = summer(frame, args.days[0], args.every, args.fixed_test_days, TrainConfig.from_dict(base),
                          args.policy, tuple(args.modes), base_policy, args.label)
        _report(f"Versions of a summer on {source}", list(rows[0]), rows, source, args.json)
        return 0
    rows = []
    for days in args.days:
        sub = first_days(frame, days)
        for kind in args.kinds:
            t0 = time.monotonic()
            label = f"{days}d {kind}"
            tm = train_and_evaluate(sub, kind, TrainConfig(num_threads=args.threads),
                                    progress=lambda e, tr, va, label=label: print(
                                        f"  {label} epoch {e} val {va:.3f}", file=sys.stderr, end="\r"))
            secs = time.monotonic() - t0
            m = tm.metrics
            row = {"days": days, "kind": kind, "seconds": round(secs, 1), "epochs": int(m["epochs"]),
                   "mae_c": round(m["mae_c"], 3), "trv_plus_ch": round(m["trv_plus_ch"], 3),
                   "trv_minus_ch": round(m["trv_minus_ch"], 3), "mmd": round(m["mmd"], 3)}
            if args.policy and kind == "modnn":
                from service.ml.policy import PolicyConfig, train_policy

                t1 = time.monotonic()
                train_policy(tm, sub, PolicyConfig())
                row["policy_seconds"] = round(time.monotonic() - t1, 1)
            rows.append(row)
            print(file=sys.stderr)
            print(json.dumps(row), file=sys.stderr)
    cols = ["days", "kind", "seconds", "epochs", "mae_c", "trv_plus_ch", "trv_minus_ch", "mmd"]
    if args.policy:
        cols.append("policy_seconds")
    _report(f"Training benchmark on {source}", cols, rows, source, args.json)
    return 0


def _report(title: str, cols: list[str], rows: list[dict], source: str, json_path: str | None) -> None:
    """Print ``rows`` as a markdown table under ``title``; write them to ``json_path`` if given."""
    print(f"{title}, {torch.get_num_threads()} torch thread(s)\n")
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for r in rows:
        print("| " + " | ".join(str(r.get(c, "")) for c in cols) + " |")
    if json_path:
        Path(json_path).write_text(json.dumps({"source": source, "rows": rows}, indent=2))


if __name__ == "__main__":
    raise SystemExit(main())
