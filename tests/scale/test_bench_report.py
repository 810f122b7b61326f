"""benchmarks/run.py's report: the ingest table parser, the README table, the marker replacement, the demo's wall time."""

from __future__ import annotations

import json
from pathlib import Path

from benchmarks import run

RESULTS = Path(run.REPO) / "benchmarks" / "results.json"


def test_the_ingest_table_is_parsed() -> None:
    text = ("backend      insert readings/s (median)   re-post readings/s (median)\n"
            "sqlite                           26,677                        32,205\n"
            "postgres                         32,117                        53,173\n")
    assert run.parse_ingest(text) == {
        "sqlite": {"insert_per_s": 26677.0, "unchanged_per_s": 32205.0},
        "postgres": {"insert_per_s": 32117.0, "unchanged_per_s": 53173.0},
    }


def test_the_table_has_every_benchmark_of_the_committed_results() -> None:
    results = json.loads(RESULTS.read_text())
    table = run.render(results, (1428.3, "docs/demo/kpis.json", 13))
    for needle in ("SQLite: new / re-posted readings/s", "Postgres: p50 / p99 ms", "16 clients",
                   "60 days: ModNN s", "EnergyPlus summer alone", "x EnergyPlus alone",
                   "decisions/s over the wall time", "training runs per building (overlapping)",
                   "MiB per building-year"):
        assert needle in table, needle
    assert "not measured" in run.render(results, None)
    rows = [line for line in table.splitlines() if line.startswith("| ")]
    assert all(line.count(" | ") == 2 for line in rows), rows  # three columns on every row


def test_only_the_text_between_the_markers_changes(tmp_path: Path) -> None:
    readme = tmp_path / "README.md"
    before, after = "# Title\n\n## Benchmarks\n\n", "\n\n## Next\nkept\n"
    readme.write_text(before + f"{run.START_MARK}\nold\n{run.END_MARK}" + after)
    assert run.update_readme(readme, "| new |")
    assert readme.read_text() == before + f"{run.START_MARK}\n| new |\n{run.END_MARK}" + after
    plain = tmp_path / "PLAIN.md"
    plain.write_text("no markers\n")
    assert not run.update_readme(plain, "| new |") and plain.read_text() == "no markers\n"


def test_the_demo_wall_time_is_read_only_from_a_full_summer(tmp_path: Path) -> None:
    june = tmp_path / "june.json"
    june.write_text(json.dumps({"config": {"start": "2017-06-01", "end": "2017-06-30"}, "wall_seconds": 300.0}))
    summer = tmp_path / "summer.json"
    summer.write_text(json.dumps({"config": {"start": "2017-06-01", "end": "2017-08-31"}, "wall_seconds": 900.5,
                                  "training_runs": [{}, {}]}))
    assert run.demo_wall((tmp_path / "missing.json", june)) is None
    wall, where, runs = run.demo_wall((june, summer))  # type: ignore[misc]
    assert (wall, runs) == (900.5, 2) and where.endswith("summer.json")
