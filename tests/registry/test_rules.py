"""Pure rules of the registry and the triggers: which candidate to promote, where rollback goes, when to retrain."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import UTC, datetime, timedelta

import pytest

from service.config import MODEL_KINDS, Settings
from service.domain.registry import Candidate, choose_promotion, failing_checks, rollback_target
from service.domain.training import STEP, data_trigger_end


def test_choose_promotion_takes_the_lowest_mae_that_passed() -> None:
    modnn = Candidate(key=0, kind="modnn", gate_passed=True, mae_c=0.6)
    lstm = Candidate(key=1, kind="lstm", gate_passed=True, mae_c=0.4)
    assert choose_promotion([modnn, lstm]) == lstm
    assert choose_promotion([modnn, Candidate(key=1, kind="lstm", gate_passed=False, mae_c=0.1)]) == modnn


def test_choose_promotion_none_when_nothing_passed() -> None:
    assert choose_promotion([]) is None
    assert choose_promotion([Candidate(key=0, kind="modnn", gate_passed=False, mae_c=0.5)]) is None
    assert choose_promotion([Candidate(key=0, kind="modnn", gate_passed=True, mae_c=None)]) is None


def test_choose_promotion_tie_goes_to_modnn_then_order() -> None:
    lstm = Candidate(key=0, kind="lstm", gate_passed=True, mae_c=0.5)
    modnn = Candidate(key=1, kind="modnn", gate_passed=True, mae_c=0.5)
    assert choose_promotion([lstm, modnn]) == modnn
    a = Candidate(key=0, kind="modnn", gate_passed=True, mae_c=0.5)
    b = Candidate(key=1, kind="modnn", gate_passed=True, mae_c=0.5)
    assert choose_promotion([a, b]) == a


@dataclass
class Entry:
    action: str
    from_version: int | None
    to_version: int | None


def test_rollback_walks_back_along_the_log_like_a_stack() -> None:
    log = [Entry("auto_promote", None, 1), Entry("reject", 1, 2), Entry("promote", 1, 3), Entry("force_promote", 3, 4)]
    assert rollback_target(log) == 3
    log.append(Entry("rollback", 4, 3))
    assert rollback_target(log) == 1
    log.append(Entry("rollback", 3, 1))
    assert rollback_target(log) is None  # v1 was the first champion: nothing before it
    assert rollback_target([]) is None
    assert rollback_target([Entry("auto_promote", None, 1)]) is None


def test_failing_checks_of_a_missing_report_fail() -> None:
    assert failing_checks(None) and failing_checks({})
    report = {"passed": False, "checks": [{"name": "mmd", "passed": False}, {"name": "mae_c", "passed": True}]}
    assert [c["name"] for c in failing_checks(report)] == ["mmd"]


T0 = datetime(2017, 6, 1, 7, 15, tzinfo=UTC)  # 00:15 local (UTC-7): the first reading of a day


def test_first_training_fires_at_the_reading_that_completes_the_days() -> None:
    complete = T0 + timedelta(days=14) - STEP  # the 14 * 96-th reading
    kw = dict(first_ts=T0, last_run_end=None, every_days=7, first_days=14)
    assert data_trigger_end(latest_ts=complete - STEP, **kw) is None  # type: ignore[arg-type]
    assert data_trigger_end(latest_ts=complete, **kw) == complete  # type: ignore[arg-type]
    # A batch that went past it: the run still ends at the completing reading.
    assert data_trigger_end(latest_ts=complete + timedelta(days=2), **kw) == complete  # type: ignore[arg-type]
    assert data_trigger_end(first_ts=None, latest_ts=None, last_run_end=None, every_days=7, first_days=14) is None


def test_retraining_fires_after_n_new_days_since_the_last_run_end() -> None:
    end = T0 + timedelta(days=14) - STEP
    kw = dict(first_ts=T0, last_run_end=end, every_days=7, first_days=14)
    assert data_trigger_end(latest_ts=end + timedelta(days=7) - STEP, **kw) is None  # type: ignore[arg-type]
    assert data_trigger_end(latest_ts=end + timedelta(days=9), **kw) == end + timedelta(days=7)  # type: ignore[arg-type]


def test_settings_model_kinds_match_the_ml_package() -> None:
    from service.ml.models import MODEL_KINDS as ML_KINDS

    assert set(MODEL_KINDS) == set(ML_KINDS)
    with pytest.raises(ValueError, match="training_kinds"):
        Settings(_env_file=None, training_kinds="modnn,transformer")  # type: ignore[call-arg]
    assert Settings(_env_file=None, training_kinds="lstm").training_kinds == ["lstm"]  # type: ignore[call-arg]
