"""The decision path's forecast read, in-process: ``forecasts.winning_weather`` vs the winners query.

    python -m benchmarks.forecast_read_bench                    # SQLite and Postgres
    python -m benchmarks.forecast_read_bench --backend sqlite --calls 200

One building gets 14 days of hourly day-ahead issues (336 issues of 96 points, stored with
``forecasts.ingest``, as the bridge posts them), then the horizon a decision at the last issue's time
reads (96 steps, ~1200 stored points of 24 overlapping issues) is read ``--calls`` times by
``winning_weather`` (what ``decide`` calls) and by the winners query over ``forecast_points``
(``winners_statement(dialect, "weather")``, what ``winning_weather`` ran before ``forecast_latest``);
the median and p90 in ms are printed. Each call runs in a transaction already open (a ``SELECT 1``
before the clock starts, a rollback after it stops), as in ``decide``, where the readings query comes
first; so the numbers are the statement, its rows and their conversion, not BEGIN. The statistics are
fresh (ANALYZE after the posts). Postgres gets a throw-away database, dropped afterwards.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from datetime import UTC, datetime, timedelta
from pathlib import Path
from types import SimpleNamespace

from sqlalchemy import text

from benchmarks.ingest_bench import DEFAULT_POSTGRES_URL, _drop_postgres_database, _postgres_database
from service.domain import buildings, forecasts
from service.storage import migrate
from service.storage.db import make_engine, make_sessionmaker

T0 = datetime(2024, 6, 1, tzinfo=UTC)
STEP = timedelta(minutes=15)
H = timedelta(hours=1)


def _populate(session, building_id: str, days: int) -> datetime:  # type: ignore[no-untyped-def]
    issued = T0
    for h in range(24 * days):
        issued = T0 + h * H
        points = [
            SimpleNamespace(timestamp=issued + STEP * (k + 1), outdoor_temp_c=20.0 + (h % 7) + k / 100,
                            solar_w_m2=float((h * 37 + k) % 900))
            for k in range(96)
        ]
        forecasts.ingest(session, building_id=building_id, issued_at=issued, points=points, values_checked=True)
    return issued  # the latest issue: the decision is asked at its time


def _time(session, fn, calls: int) -> tuple[float, float]:  # type: ignore[no-untyped-def]
    ms = []
    for _ in range(calls):
        session.execute(text("SELECT 1"))  # the transaction is open, as after decide's readings query
        t = time.perf_counter()
        fn()
        ms.append((time.perf_counter() - t) * 1000)
        session.rollback()
    ms.sort()
    return statistics.median(ms), ms[int(0.9 * len(ms))]


def run(url: str, *, days: int, calls: int) -> dict[str, object]:
    """Populate a migrated database at ``url`` and time both reads; return the numbers."""
    migrate.upgrade(url)
    engine = make_engine(url)
    try:
        session = make_sessionmaker(engine)()
        building_id = buildings.create(session, name="bench", timezone="UTC")[0].id
        t = time.perf_counter()
        at = _populate(session, building_id, days)
        populate_s = time.perf_counter() - t
        with engine.begin() as conn:
            conn.execute(text("ANALYZE"))
        start, end = at + STEP, at + 97 * STEP
        old = forecasts.winners_statement(engine.dialect.name, "weather", as_of=False)
        params = {"building_id": building_id, "start": start, "end": end}

        def new_read() -> None:
            assert len(forecasts.winning_weather(session, building_id=building_id, start=start, end=end)) == 96

        def old_read() -> None:
            assert len(session.execute(old, params).all()) == 96

        assert forecasts.winning_weather(session, building_id=building_id, start=start, end=end) == \
            session.execute(old, params).all()
        session.rollback()
        for fn in (new_read, old_read):  # warm up (statement caches, pages)
            _time(session, fn, 20)
        new = _time(session, new_read, calls)
        before = _time(session, old_read, calls)
        n_points = session.scalar(text("SELECT count(*) FROM forecast_points"))
        session.close()
        return {"points": n_points, "populate_s": round(populate_s, 1),
                "winning_weather_ms": [round(v, 3) for v in new], "winners_query_ms": [round(v, 3) for v in before]}
    finally:
        engine.dispose()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--backend", choices=("sqlite", "postgres", "both"), default="both")
    parser.add_argument("--days", type=int, default=14)
    parser.add_argument("--calls", type=int, default=200)
    parser.add_argument("--postgres-url", default=os.environ.get("MODNN_BENCH_POSTGRES_URL", DEFAULT_POSTGRES_URL))
    args = parser.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f}")
    for backend in ("sqlite", "postgres") if args.backend == "both" else (args.backend,):
        if backend == "sqlite":
            with tempfile.TemporaryDirectory() as tmp:
                out = run(f"sqlite:///{Path(tmp) / 'bench.db'}", days=args.days, calls=args.calls)
        else:
            url, conninfo = _postgres_database(args.postgres_url)
            try:
                out = run(url, days=args.days, calls=args.calls)
            finally:
                _drop_postgres_database(url, conninfo)
        print(f"{backend}: {out['points']} forecast points (posted in {out['populate_s']} s); median / p90 of "
              f"{args.calls} calls: winning_weather {out['winning_weather_ms'][0]} / {out['winning_weather_ms'][1]} ms, "
              f"winners query over forecast_points {out['winners_query_ms'][0]} / {out['winners_query_ms'][1]} ms")
    print(f"load average {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
