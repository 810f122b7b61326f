"""Training-time benchmark: ModNN and LSTM (and the control-law policy) on 14, 30 and 60 days.

Usage::

    python benchmarks/train_bench.py --readings readings.csv [--days 14 30 60] [--json out.json]

Without ``--readings`` it uses the RC fake building of the tests. Each run
trains with the default TrainConfig on the first N days (time split inside
them) and reports wall seconds (training + evaluation), epochs and the
test metrics; ``--policy`` also trains the control law on the frozen ModNN.
Prints a markdown table. Target (issue 2): 60 days under 90 s on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from service.ml.data import ReadingsFrame, load_readings_csv  # noqa: E402
from service.ml.train import TrainConfig, train_and_evaluate  # noqa: E402


def first_days(frame: ReadingsFrame, days: int) -> ReadingsFrame:
    """Return the rows of the first ``days`` local days."""
    d = frame.local_day()
    return frame.slice(0, int(np.searchsorted(d, d[0] + days, side="left")))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--readings", help="readings CSV (default: the RC fake of tests/ml)")
    ap.add_argument("--days", type=int, nargs="+", default=[14, 30, 60])
    ap.add_argument("--kinds", nargs="+", default=["modnn", "lstm"])
    ap.add_argument("--policy", action="store_true", help="also train the control-law policy on the ModNN")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (the trainer's default is 1)")
    ap.add_argument("--json", help="write the rows as JSON here")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.readings:
        frame = load_readings_csv(args.readings)
        source = Path(args.readings).name
    else:
        from tests.ml.rc_fake import simulate

        frame = simulate(days=max(args.days), seed=0)
        source = "RC fake"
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
    print(f"Training benchmark on {source}, {torch.get_num_threads()} torch thread(s)\n")
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for r in rows:
        print("| " + " | ".join(str(r.get(c, "")) for c in cols) + " |")
    if args.json:
        Path(args.json).write_text(json.dumps({"source": source, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
