"""``modnn train``: train a ModNN or LSTM model offline from a readings CSV.

Writes ``OUT/report.json`` (kind, metrics, gate, train_seconds, data window,
history) and ``OUT/model.pt`` (the checkpoint bytes, see
service.ml.train.load_checkpoint). Progress goes to stderr, one line per epoch.
Exit codes: 0 trained (whatever the gate says), 2 bad input.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from service.ml.data import DataError, load_readings_csv
from service.ml.gate import GateThresholds, evaluate_gate
from service.ml.models import MODEL_KINDS
from service.ml.train import TrainConfig, train_and_evaluate


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = TrainConfig()
    g = GateThresholds()
    parser.add_argument("--readings", required=True, help="CSV with columns " + ",".join(
        ["timestamp", "zone_temp_c", "outdoor_temp_c", "solar_w_m2", "occupancy", "hvac_power_w",
         "supply_airflow_m3s"]))
    parser.add_argument("--kind", required=True, choices=sorted(MODEL_KINDS), help="model kind")
    parser.add_argument("--out", required=True, help="output directory (report.json, model.pt)")
    parser.add_argument("--test-fraction", type=float, default=d.test_fraction, help="last share of days held out")
    parser.add_argument("--max-epochs", type=int, default=d.max_epochs)
    parser.add_argument("--max-seconds", type=float, default=d.max_train_seconds, help="wall budget of training")
    parser.add_argument("--seed", type=int, default=d.seed)
    parser.add_argument("--mmd-max", type=float, default=g.mmd_max, help="gate: MMD threshold")
    parser.add_argument("--mae-max", type=float, default=g.mae_max_c, help="gate: MAE threshold, degC")
    parser.add_argument("--champion-mae", type=float, default=None, help="gate: champion's MAE on the same test")
    parser.add_argument("--quiet", action="store_true", help="no per-epoch progress")


def run(args: argparse.Namespace) -> int:
    try:
        frame = load_readings_csv(args.readings)
    except (DataError, OSError) as err:
        print(f"modnn train: {err}", file=sys.stderr)
        return 2
    cfg = TrainConfig(test_fraction=args.test_fraction, max_epochs=args.max_epochs,
                      max_train_seconds=args.max_seconds, seed=args.seed)
    t0 = time.monotonic()

    def progress(epoch: int, train_loss: float, val_loss: float) -> None:
        if not args.quiet:
            print(f"epoch {epoch:3d}  train MSE {train_loss:.4f} degC^2  val MSE {val_loss:.4f} degC^2  "
                  f"{time.monotonic() - t0:6.1f}s", file=sys.stderr, flush=True)

    try:
        tm = train_and_evaluate(frame, args.kind, cfg, progress=progress)
    except DataError as err:
        print(f"modnn train: {err}", file=sys.stderr)
        return 2
    seconds = time.monotonic() - t0
    gate = evaluate_gate(tm.metrics, GateThresholds(mmd_max=args.mmd_max, mae_max_c=args.mae_max),
                         champion_mae=args.champion_mae)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "model.pt").write_bytes(tm.to_bytes())
    report = {
        "kind": tm.kind,
        "metrics": tm.metrics,
        "gate": gate.to_dict(),
        "train_seconds": seconds,
        "data_window": tm.data_window,
        "config": {"train": {k: v for k, v in cfg.__dict__.items() if k != "model"}, "model": cfg.model.__dict__},
        "history": tm.history,
        "checkpoint": "model.pt",
    }
    (out / "report.json").write_text(json.dumps(report, indent=2))
    m = tm.metrics
    print(f"{tm.kind}: MAE {m['mae_c']:.3f} degC  RMSE {m['rmse_c']:.3f}  MAPE {m['mape_pct']:.2f}%  "
          f"TRV+ {m['trv_plus_ch']:.4g}  TRV- {m['trv_minus_ch']:.4g} degC*h  MMD {m['mmd']:.4f}  "
          f"dT/du min {m['jacobian_min']:.4g} degC/kW  TRV probe {m['trv_probe_ch']:.4g} degC*h  "
          f"gate {'PASSED' if gate.passed else 'FAILED'}  ({seconds:.1f}s) -> {out / 'report.json'}")
    return 0
