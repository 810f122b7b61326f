"""benchmarks/run.py's report: the ingest table parser, each benchmark's block on docs/benchmarks.md, the
marker replacement, the demo's wall time."""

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


PAGE = Path(run.REPO) / "docs" / "benchmarks.md"
# The committed page renders from the committed demo record (out/demo/ is a local run's).
COMMITTED_DEMO = (Path(run.REPO) / "docs" / "demo" / "kpis.json",)


def test_each_benchmark_of_the_committed_results_has_its_block() -> None:
    results = json.loads(RESULTS.read_text())
    blocks = run.render_blocks(results, COMMITTED_DEMO)
    assert list(blocks) == list(run.BLOCKS)
    needles = {"ingest": ("| SQLite |", "| Postgres |", "new readings/s"),
               "decision": ("| SQLite | 1 |", "| Postgres | 16 |", "/healthz p50 ms"),
               "training": ("| 60 | ModNN |", "| 60 | LSTM |", "control law s"),
               "energyplus": ("EnergyPlus summer alone", "x EnergyPlus alone"),
               "fleet": ("decisions/s over the wall time", "training runs per building (overlapping)",
                         "MiB per building-year")}
    for name, body in blocks.items():
        first = body.splitlines()[0]
        assert first.startswith("Measured 20") and "2-core machine" in first, (name, first)
        for needle in needles[name]:
            assert needle in body, (name, needle)
        rows = [line for line in body.splitlines() if line.startswith("| ")]
        assert len({line.count(" | ") for line in rows}) == 1, (name, rows)  # one width per table
    assert "not measured" in run.render_blocks(results, ())["energyplus"]
    assert run.render_blocks({})["fleet"].startswith("Not measured")


def test_the_page_holds_what_render_only_writes() -> None:
    """Every block of docs/benchmarks.md is what ``--render-only`` writes from benchmarks/results.json:
    a block missing, stale or edited by hand fails."""
    blocks = run.render_blocks(json.loads(RESULTS.read_text()), COMMITTED_DEMO)
    text = PAGE.read_text(encoding="utf-8")
    for name, body in blocks.items():
        start, end = run.markers(name)
        assert text.count(start) == 1 and text.count(end) == 1, f"docs/benchmarks.md lacks the {name} block"
        assert text.split(start, 1)[1].split(end, 1)[0] == f"\n{body}\n", (
            f"docs/benchmarks.md's {name} block is not regenerated: run python -m benchmarks.run --render-only")


def test_every_block_is_rewritten_and_nothing_else(tmp_path: Path) -> None:
    page = tmp_path / "page.md"
    names = ("ingest", "fleet")
    parts = ["# Title\n"] + [f"## {n}\nkept {n}\n{run.markers(n)[0]}\nold\n{run.markers(n)[1]}\n" for n in names]
    page.write_text("\n".join(parts))
    assert run.update_page(page, {"ingest": "| new ingest |", "fleet": "| new fleet |"}) == []
    expected = ["# Title\n"] + [f"## {n}\nkept {n}\n{run.markers(n)[0]}\n| new {n} |\n{run.markers(n)[1]}\n"
                                 for n in names]
    assert page.read_text() == "\n".join(expected)
    assert run.update_page(page, {"ingest": "| again |", "decision": "| d |"}) == ["decision"]
    assert "| again |" in page.read_text() and "| new fleet |" in page.read_text()
    plain = tmp_path / "PLAIN.md"
    plain.write_text("no markers\n")
    assert run.update_page(plain, {"ingest": "| new |"}) == ["ingest"] and plain.read_text() == "no markers\n"


def test_render_only_fails_on_a_page_without_a_block(tmp_path: Path) -> None:
    page = tmp_path / "page.md"
    page.write_text("".join(f"{run.markers(n)[0]}\n{run.markers(n)[1]}\n" for n in run.BLOCKS if n != "training"))
    assert run.main(["--render-only", "--out", str(RESULTS), "--readme", str(page)]) == 1
    text = page.read_text()
    assert "| SQLite |" in text and "decisions/s over the wall time" in text


def test_the_demo_wall_time_is_read_only_from_a_full_summer(tmp_path: Path) -> None:
    june = tmp_path / "june.json"
    june.write_text(json.dumps({"config": {"start": "2017-06-01", "end": "2017-06-30"}, "wall_seconds": 300.0}))
    summer = tmp_path / "summer.json"
    summer.write_text(json.dumps({"config": {"start": "2017-06-01", "end": "2017-08-31"}, "wall_seconds": 900.5,
                                  "training_runs": [{"status": "succeeded"}, {"status": "failed"},
                                                    {"status": "queued"}]}))  # queued as the demo ended: not run
    assert run.demo_wall((tmp_path / "missing.json", june)) is None
    wall, where, runs = run.demo_wall((june, summer))  # type: ignore[misc]
    assert (wall, runs) == (900.5, 2) and where.endswith("summer.json")
