"""benchmarks.decision_ab's own parts (the benchmark itself trains a champion and runs two servers:
`python -m benchmarks.decision_ab`, docs/benchmarks.md "Two versions side by side")."""

from __future__ import annotations

from pathlib import Path

import pytest

from benchmarks import decision_ab


def test_it_refuses_a_directory_that_is_not_a_checkout(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        decision_ab.main(["--old", str(tmp_path)])
    assert exc.value.code == 2
    assert f"{tmp_path} is not a checkout of this service" in capsys.readouterr().err


def test_percentiles_are_of_the_sorted_latencies() -> None:
    xs = [float(x) for x in range(100, 0, -1)]  # 100 ... 1, unsorted
    # decision_bench's percentile (nearest rank of q * (n - 1)), so the two benchmarks' figures compare
    assert decision_ab._pcts(xs) == {"p10_ms": 11.0, "p50_ms": 50.5, "p90_ms": 90.0, "p99_ms": 99.0}
