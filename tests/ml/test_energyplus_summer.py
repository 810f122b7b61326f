"""ModNN vs LSTM on the EnergyPlus summer (Denver, baseline on-off), the real testbed.

Runs ``modnn-bridge run --controller baseline`` for June 1 - Aug 31 (a few
seconds), trains both kinds with a reduced wall budget and asserts only the
guarantee (ModNN TRV+ = TRV- = 0) and sane accuracy; the numbers are printed
and written next to the run for the README table (the paper: MAE ModNN 0.75,
LSTM 0.36 degC; MMD 0.05 vs 0.14).
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from service.ml.data import load_readings_csv
from service.ml.gate import evaluate_gate
from service.ml.train import TrainConfig, train_and_evaluate

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def summer(tmp_path_factory):
    out = tmp_path_factory.mktemp("bl")
    cmd = [sys.executable, "-c", "from simulator_bridge.cli import main; raise SystemExit(main())",
           "run", "--controller", "baseline", "--out", str(out), "--start", "2017-06-01", "--end", "2017-08-31",
           "--seed", "0", "--quiet"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, f"EnergyPlus testbed failed: {proc.stderr[-2000:]}"
    return load_readings_csv(out / "readings.csv"), out


def test_modnn_vs_lstm_on_energyplus_summer(summer):
    frame, out = summer
    assert len(frame) == 92 * 96
    res = {}
    for kind in ("modnn", "lstm"):
        tm = train_and_evaluate(frame, kind, TrainConfig(max_train_seconds=25.0))
        res[kind] = {k: tm.metrics[k] for k in ("mae_c", "rmse_c", "mape_pct", "trv_plus_ch", "trv_minus_ch", "mmd")}
        res[kind]["gate_passed"] = evaluate_gate(tm.metrics).passed
    (out / "ml_summary.json").write_text(json.dumps(res, indent=2))
    print(json.dumps(res, indent=2))
    assert res["modnn"]["trv_plus_ch"] == 0.0 and res["modnn"]["trv_minus_ch"] == 0.0
    assert res["modnn"]["mae_c"] < 1.0 and res["lstm"]["mae_c"] < 1.5
