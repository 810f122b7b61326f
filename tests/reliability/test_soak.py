"""The soak in CI: 20 gateways against a real ``modnn serve`` for a minute (benchmarks/soak.py; `make soak` runs 10).

Asserts: every request answered 2xx, no traceback in the server's log, the server's resident
memory at the end within noise of the start, and no gross latency degradation. The latency
bound is loose on purpose: CI shares two cores with whatever else runs, and a tail latency
doubles with the load of the machine; the memory bound is the leak detector.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from benchmarks import soak

SECONDS = float(os.environ.get("MODNN_SOAK_SECONDS", "60"))
# A minute is mostly the warm-up: the 10-minute soak grew ~9 MiB in its first two minutes (allocator
# arenas of the worker threads, SQLite's page cache, the per-day caches) and then stayed flat.
RSS_NOISE_MIB = 16.0
RSS_NOISE_FRACTION = 0.15


def test_soak_one_minute(tmp_path: Path) -> None:
    result = soak.run(duration_s=SECONDS, gateways=20, interval_s=0.5, warmup_s=8.0, window=0.25,
                      max_requests=40_000, work_dir=tmp_path)
    print("soak result:", soak.markdown(result))
    (tmp_path / "soak.json").write_text(json.dumps(result, indent=2))
    c = result["config"]
    assert result["requests"] >= 0.5 * SECONDS * c["gateways"] / c["interval_s"] * 2  # the load really ran
    assert result["errors"] == 0, result["statuses"]
    assert result["server_log_tracebacks"] == 0
    rss = result["rss_mb"]
    assert rss["growth"] <= max(RSS_NOISE_MIB, RSS_NOISE_FRACTION * rss["start"]), rss
    start, end = result["latency_start"]["all"], result["latency_end"]["all"]
    assert end["p50_ms"] <= 3 * start["p50_ms"] + 100, (start, end)
