"""A short closed loop through a real `modnn serve` process and real EnergyPlus.

Ten simulated days, training after five, tiny epochs. The gate thresholds are
opened for this test only (MODNN_GATE_*): it checks the loop's structure and
bounds — every step decided, fallback before the champion, policy after, every
reading stored once — not model quality, which tests/ml and tests/registry cover.
"""

from __future__ import annotations

import csv
import datetime as dt
import json
import os
import sqlite3
import subprocess
import sys

import pytest

pytestmark = pytest.mark.slow

DAYS = 10
STEPS = DAYS * 96


@pytest.fixture(scope="module")
def demo_out(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "run"
    env = dict(os.environ)
    env.update(
        {
            "MODNN_GATE_MMD_MAX": "10",
            "MODNN_GATE_MAE_MAX_C": "10",
            "MODNN_POLICY_MAX_EPOCHS": "3",
            # a shared CI machine can be slow; this test checks structure, the latency budget has its own tests
            "MODNN_DECISION_BUDGET_MS": "5000",
            "MODNN_TRAINING_CONFIG": json.dumps({"patience": 2}),
        }
    )
    cmd = [
        sys.executable, "-m", "service.cli", "demo", "--out", str(out), "--start", "2017-06-01",
        "--end", f"2017-06-{DAYS:02d}", "--first-training-days", "5", "--max-epochs", "3", "--kinds", "modnn",
        "--challenger", "none", "--no-report-figures",
    ]
    result = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stderr[-4000:]
    return out, result


def test_every_step_was_decided_by_the_service(demo_out):
    out, _ = demo_out
    with open(out / "modnn" / "decisions.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == STEPS
    assert all(r["source"] in ("service-policy", "service-fallback", "local-baseline") for r in rows)
    kpis = json.loads((out / "modnn" / "kpis.json").read_text())
    counts = kpis["controller_counts"]
    # The service answered (nearly) every step; a step it did not answer within the bridge's 2 s
    # timeout is decided by the bridge's local baseline and counted, never skipped.
    assert sum(counts.values()) == STEPS
    assert counts.get("local-baseline", 0) <= STEPS // 100, counts


def test_fallback_before_the_champion_policy_after(demo_out):
    out, _ = demo_out
    db = sqlite3.connect(out / "modnn.db")
    decisions = db.execute(
        "select ts, source, model_version, supply_airflow_m3s, reason from decisions order by ts"
    ).fetchall()
    assert len(decisions) >= STEPS - STEPS // 100
    sources = [d[1] for d in decisions]
    first_policy = sources.index("policy")
    assert set(sources[:first_policy]) == {"fallback"}
    # the first champion comes after five days of readings
    assert first_policy >= 5 * 96 - 1
    after = decisions[first_policy:]
    # after the first policy decision the control law decides, except while a new champion loads
    assert all((d[1] == "policy" and d[2] is not None) or d[4].startswith("model_loading") for d in after), {
        d[4][:40] for d in after if d[1] != "policy"
    }
    assert all(0.0 <= d[3] <= 0.16 for d in decisions)
    promoted = db.execute("select count(*) from model_versions where status = 'champion'").fetchone()[0]
    assert promoted == 1


def test_readings_complete_and_kpis_written(demo_out):
    out, _ = demo_out
    db = sqlite3.connect(out / "modnn.db")
    n, distinct = db.execute("select count(*), count(distinct ts) from readings").fetchone()
    assert n == distinct == STEPS
    first, last = db.execute("select min(ts), max(ts) from readings").fetchone()
    assert dt.datetime.fromisoformat(first).replace(tzinfo=dt.UTC) == dt.datetime(2017, 6, 1, 7, 15, tzinfo=dt.UTC)
    assert dt.datetime.fromisoformat(last).replace(tzinfo=dt.UTC) == dt.datetime(2017, 6, 11, 7, 0, tzinfo=dt.UTC)
    report = json.loads((out / "kpis.json").read_text())
    for who in ("baseline", "modnn", "full_airflow"):
        for key in ("occupied_violation_ch", "cooling_energy_kwh", "peak_15_18_w", "mean_daily_peak_15_18_w"):
            assert report[who][key] >= 0.0
    # the reference run cools at full airflow in every interval: no less comfort and no less energy than
    # the baseline on the same days (EnergyPlus, same seed)
    full, base = report["full_airflow"], report["baseline"]
    assert full["days"] == base["days"]
    assert full["occupied_violation_ch"] <= base["occupied_violation_ch"] + 1e-6
    assert full["cooling_energy_kwh"] >= base["cooling_energy_kwh"]
    assert report["models"]["modnn"]["status"] == "champion"
    assert report["decisions"]["by_source"]["policy"] > 0
    assert (out / "report.md").read_text().startswith("# Closed-loop virtual testbed")


def test_reference_controllers_ran_on_the_same_days_and_are_in_the_report(demo_out):
    from service.demo import reference_runs

    out, _ = demo_out
    report = json.loads((out / "kpis.json").read_text())
    refs = report["references"]
    runs = reference_runs()
    assert set(refs) == {r.name for r in runs}
    for r in runs:
        assert refs[r.name]["days"] == report["modnn"]["days"] == report["baseline"]["days"] > 0
        counts = json.loads((out / r.name / "kpis.json").read_text())["controller_counts"]
        assert counts == {f"local-{r.controller}": STEPS}, (r.name, counts)
    # Physics on the same days: a lower constant setpoint costs energy and buys comfort.
    for kind, setpoints in (("thermostat", ("23", "23.5", "24")), ("pi", ("23.5", "23.75", "23.9"))):
        ks = [refs[f"{kind}_{sp}"] for sp in setpoints]
        assert ks[0]["cooling_energy_kwh"] > ks[1]["cooling_energy_kwh"] > ks[2]["cooling_energy_kwh"], kind
        assert ks[0]["occupied_violation_ch"] <= ks[1]["occupied_violation_ch"] <= ks[2]["occupied_violation_ch"]
    comp = report["control_comparison"]
    assert comp["best_reference"] in refs and comp["best_reference"] in comp["reference_front"]
    assert len(comp["per_reference"]) == len(runs)
    md = (out / "report.md").read_text()
    for r in runs:
        assert f"| {r.label} |" in md, r.label
    assert "| **ModNN service** |" in md and "Best reference controller:" in md
