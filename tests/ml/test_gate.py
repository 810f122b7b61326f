"""The gate is a pure function of metrics and thresholds."""

from __future__ import annotations

import math

from service.ml.gate import GateThresholds, evaluate_gate

GOOD = {"mae_c": 0.4, "rmse_c": 0.5, "mape_pct": 1.5, "trv_plus_ch": 0.0, "trv_minus_ch": 0.0, "mmd": 0.05,
        "jacobian_min": 0.006, "trv_probe_ch": 0.0}


def names(report):
    return {c.name: c for c in report.checks}


def test_good_first_model_passes_on_its_checks():
    r = evaluate_gate(GOOD, GateThresholds())
    assert r.passed
    c = names(r)
    assert set(c) == {"trv_plus_ch", "trv_minus_ch", "mmd", "mae_c", "jacobian_min", "trv_probe_ch", "champion_mae"}
    assert c["champion_mae"].passed and "no champion" in c["champion_mae"].reason
    d = r.to_dict()
    assert d["passed"] is True and d["checks"][0].keys() == {"name", "value", "threshold", "passed", "reason"}


def test_first_model_is_not_passed_without_its_checks():
    assert not evaluate_gate({}, GateThresholds()).passed  # nothing measured: nothing passes
    bad = dict(GOOD, trv_minus_ch=1e-12)  # exactly zero means exactly zero
    r = evaluate_gate(bad)
    assert not r.passed and not names(r)["trv_minus_ch"].passed


def test_each_threshold():
    th = GateThresholds(mmd_max=0.1, mae_max_c=0.5)
    assert not evaluate_gate(dict(GOOD, mmd=0.11), th).passed
    assert not evaluate_gate(dict(GOOD, mae_c=0.51), th).passed
    assert not evaluate_gate(dict(GOOD, trv_plus_ch=5.4), th).passed
    assert not evaluate_gate(dict(GOOD, mmd=math.nan), th).passed
    assert evaluate_gate(dict(GOOD, mmd=0.1, mae_c=0.5), th).passed


def test_checks_beyond_the_recorded_data():
    # jacobian_min is a lower bound: 0 itself passes, any negative entry fails; missing fails.
    assert evaluate_gate(dict(GOOD, jacobian_min=0.0)).passed
    r = evaluate_gate(dict(GOOD, jacobian_min=-1e-12))
    assert not r.passed and names(r)["jacobian_min"].reason.endswith("< 0")
    assert not evaluate_gate({k: v for k, v in GOOD.items() if k != "jacobian_min"}).passed
    assert not evaluate_gate(dict(GOOD, jacobian_min=math.inf)).passed
    # trv_probe_ch: exactly zero, like TRV.
    r = evaluate_gate(dict(GOOD, trv_probe_ch=1e-12))
    assert not r.passed and [c.name for c in r.checks if not c.passed] == ["trv_probe_ch"]
    assert evaluate_gate(dict(GOOD, jacobian_min=-0.1), GateThresholds(jacobian_min_c_per_kw=-0.2)).passed


def test_champion_margin():
    th = GateThresholds(champion_margin_c=0.05)
    assert evaluate_gate(GOOD, th, champion_mae=0.36).passed  # 0.40 <= 0.41
    r = evaluate_gate(GOOD, th, champion_mae=0.3)
    assert not r.passed and "worse than" in names(r)["champion_mae"].reason
