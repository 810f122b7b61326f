"""The promotion gate: a pure function of the metrics and a threshold config.

Checks (DESIGN.md "Registry and gates"), each a CheckRecord:

- ``trv_plus_ch`` and ``trv_minus_ch``: exactly 0 degC*h (``trv_max_ch`` = 0.0
  by default; the TRV is computed in float64 and is exactly 0 for ModNN, so no
  epsilon is needed).
- ``mmd`` <= ``mmd_max`` (default 0.12, calibrated on the RC fake and the
  EnergyPlus summer: see docs/models.md, "The models and their metrics"). With the
  linear prior of service.ml.train, ModNN on the first 14 and 21 days scores
  0.05-0.08 (seeds 0, 1); the estimator's own noise at that test size is
  <= 0.07 (tests/ml/test_prior.py), so the threshold was kept.
- ``mae_c`` <= ``mae_max_c`` (default 1.0 degC; the paper's ModNN has 0.75).
- ``jacobian_min`` >= ``jacobian_min_c_per_kw`` (default 0.0 degC/kW): the most negative causal
  dT/du entry an adversarial search finds inside the actuator's and the training data's range
  (service.ml.probes); for ModNN it is >= 0 in any floating point, so no tolerance.
- ``trv_probe_ch`` <= ``trv_max_ch``: TRV under probe HVAC sequences the data need not contain
  (service.ml.probes), exactly 0 for ModNN like TRV.
- ``champion_mae``: with a champion's MAE on the same test window, the
  candidate's MAE may be worse by at most ``champion_margin_c`` (default
  0.05 degC). Without a champion the check is recorded as passed with that
  reason: a first model still has to pass every absolute check above (unlike
  TFX, which blesses a first model with no baseline).

A missing or non-finite metric fails its check.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field

from service.ml.metrics import CheckRecord


@dataclass
class GateThresholds:
    """Limits of the gate (defaults documented in the module docstring)."""

    trv_max_ch: float = 0.0  # TRV+ and TRV- must not exceed this, degC*h (0 = exactly zero)
    mmd_max: float = 0.12  # Gaussian-kernel MMD of (du, dT) pairs, model vs measured
    mae_max_c: float = 1.0  # 96-step-ahead test MAE, degC
    champion_margin_c: float = 0.05  # allowed MAE worsening vs the champion on the same test window, degC
    jacobian_min_c_per_kw: float = 0.0  # the most negative dT/du entry found must be >= this, degC per kW

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class GateReport:
    passed: bool
    checks: list[CheckRecord] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {"passed": self.passed, "checks": [c.to_dict() for c in self.checks]}


def _value(metrics: Mapping[str, float], key: str) -> float | None:
    v = metrics.get(key)
    try:
        v = float(v)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _max_check(metrics: Mapping[str, float], key: str, limit: float, what: str) -> CheckRecord:
    v = _value(metrics, key)
    if v is None:
        return CheckRecord(key, None, limit, False, f"{what} is missing or not finite")
    ok = v <= limit
    return CheckRecord(key, v, limit, ok, f"{what} {v:.6g} {'<=' if ok else '>'} {limit:.6g}")


def _min_check(metrics: Mapping[str, float], key: str, limit: float, what: str) -> CheckRecord:
    v = _value(metrics, key)
    if v is None:
        return CheckRecord(key, None, limit, False, f"{what} is missing or not finite")
    ok = v >= limit
    return CheckRecord(key, v, limit, ok, f"{what} {v:.6g} {'>=' if ok else '<'} {limit:.6g}")


def evaluate_gate(metrics: Mapping[str, float], thresholds: GateThresholds | None = None,
                  champion_mae: float | None = None) -> GateReport:
    """Return the gate report of ``metrics`` (keys as TrainedModel.metrics) against ``thresholds``."""
    th = thresholds or GateThresholds()
    checks = [
        _max_check(metrics, "trv_plus_ch", th.trv_max_ch, "TRV+ (degC*h)"),
        _max_check(metrics, "trv_minus_ch", th.trv_max_ch, "TRV- (degC*h)"),
        _max_check(metrics, "mmd", th.mmd_max, "MMD"),
        _max_check(metrics, "mae_c", th.mae_max_c, "test MAE (degC)"),
        _min_check(metrics, "jacobian_min", th.jacobian_min_c_per_kw,
                   "most negative dT/du entry found by the adversarial search (degC/kW)"),
        _max_check(metrics, "trv_probe_ch", th.trv_max_ch, "TRV under probe HVAC sequences (degC*h)"),
    ]
    if champion_mae is None:
        checks.append(CheckRecord("champion_mae", None, None, True,
                                  "no champion to compare with; the absolute checks decide"))
    else:
        mae = _value(metrics, "mae_c")
        limit = float(champion_mae) + th.champion_margin_c
        if mae is None or not math.isfinite(limit):
            checks.append(CheckRecord("champion_mae", mae, limit, False, "MAE or champion MAE missing or not finite"))
        else:
            ok = mae <= limit
            checks.append(CheckRecord(
                "champion_mae", mae, limit, ok,
                f"MAE {mae:.4g} {'within' if ok else 'worse than'} champion {champion_mae:.4g} "
                f"+ margin {th.champion_margin_c:.4g} degC"))
    return GateReport(passed=all(c.passed for c in checks), checks=checks)
