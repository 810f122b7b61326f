"""`modnn train` end to end on a small CSV, bad input, and the dashboard views."""

from __future__ import annotations

import json

import numpy as np

from service.cli import main
from service.ml import inspect as I
from service.ml.train import load_checkpoint
from tests.ml.rc_fake import simulate, write_csv


def test_cli_train_writes_report_and_checkpoint(tmp_path, capsys):
    write_csv(simulate(days=8, seed=2), tmp_path / "r.csv")
    rc = main(["train", "--readings", str(tmp_path / "r.csv"), "--kind", "modnn", "--out", str(tmp_path / "o"),
               "--max-epochs", "2"])
    assert rc == 0
    err = capsys.readouterr().err
    assert "epoch   1" in err and "epoch   2" in err  # per-epoch progress on stderr
    rep = json.loads((tmp_path / "o" / "report.json").read_text())
    assert rep["kind"] == "modnn"
    assert {"mae_c", "rmse_c", "mape_pct", "trv_plus_ch", "trv_minus_ch", "mmd"} <= rep["metrics"].keys()
    assert rep["metrics"]["trv_plus_ch"] == 0.0 and rep["metrics"]["trv_minus_ch"] == 0.0
    assert isinstance(rep["gate"]["passed"], bool) and len(rep["gate"]["checks"]) == 7
    assert rep["metrics"]["jacobian_min"] > 0 and rep["metrics"]["trv_probe_ch"] == 0.0
    assert rep["train_seconds"] > 0
    tm = load_checkpoint((tmp_path / "o" / "model.pt").read_bytes())
    assert tm.metrics["mae_c"] == rep["metrics"]["mae_c"]


def test_cli_bad_input_names_row(tmp_path, capsys):
    write_csv(simulate(days=4, seed=2), tmp_path / "r.csv")
    lines = (tmp_path / "r.csv").read_text().splitlines()
    lines[11] = lines[11].replace(lines[11].split(",")[2], "nan", 1)
    (tmp_path / "r.csv").write_text("\n".join(lines) + "\n")
    rc = main(["train", "--readings", str(tmp_path / "r.csv"), "--kind", "lstm", "--out", str(tmp_path / "o")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "line 12" in err and "outdoor_temp_c" in err


def test_inspect_views_are_json(trained_modnn, rc_frame):
    tm = trained_modnn
    tr = I.window_trajectories(tm, rc_frame)
    f = tm.model_config.horizon_steps
    assert len(tr["predicted_c"]) == f and len(tr["measured_c"]) == f
    assert np.all(np.array(tr["max_cooling_c"]) <= np.array(tr["predicted_c"]))
    assert np.all(np.array(tr["no_cooling_c"]) >= np.array(tr["predicted_c"]))
    jac = I.jacobian(tm, rc_frame)
    assert len(jac["matrix"]) == f and jac["min_causal"] > 0 and jac["max_abs_noncausal"] == 0.0
    sc = I.mmd_scatter(tm, rc_frame, max_points=100)
    assert len(sc["model_pairs"]) == 100 and len(sc["data_pairs"]) == 100 and sc["mmd"] >= 0
    for view in (tr, jac, sc):
        json.dumps(view)
