"""forecast_latest on both backends: the maintained winners equal the winners query over forecast_points.

The reference is ``winners_statement`` (the full-table query the decision path ran before the table):
after every post and prune of a random sequence, ``winning_weather`` and the whole table must equal it.
"""

from __future__ import annotations

import random
import threading
import time
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import Any

import pytest
from sqlalchemy import delete, select
from sqlalchemy.engine import Engine
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session

from service.domain import buildings, forecasts
from service.storage.db import make_sessionmaker
from service.storage.models import Building, ForecastLatest, ForecastPoint, Reading

T0 = datetime(2024, 6, 1, tzinfo=UTC)
STEP = timedelta(minutes=15)
H = timedelta(hours=1)
WINDOW = 3 * 96  # the random posts land on 3 days of the grid from T0


@dataclass(frozen=True)
class P:
    timestamp: datetime
    outdoor_temp_c: float
    solar_w_m2: float


def _new_building(session: Session, name: str = "b") -> str:
    return buildings.create(session, name=name, timezone="UTC")[0].id


def _reference_weather(session: Session, building_id: str, start: datetime, end: datetime) -> list[tuple[Any, ...]]:
    stmt = forecasts.winners_statement(session.get_bind().dialect.name, "weather", as_of=False)
    return [tuple(r) for r in session.execute(stmt, {"building_id": building_id, "start": start, "end": end})]


def _reference_table(session: Session, building_id: str) -> list[tuple[Any, ...]]:
    """(ts, issued_at, outdoor, solar) of every winner, by the old query over the whole stored range."""
    start, end = datetime(1970, 1, 1, tzinfo=UTC), datetime(2100, 1, 1, tzinfo=UTC)
    return [(p.ts, p.issued_at, p.outdoor_temp_c, p.solar_w_m2)
            for p in forecasts.get_forecast(session, building_id=building_id, start=start, end=end)]


def _latest_table(session: Session, building_id: str) -> list[tuple[Any, ...]]:
    t = ForecastLatest
    stmt = select(t.ts, t.issued_at, t.outdoor_temp_c, t.solar_w_m2).where(t.building_id == building_id).order_by(t.ts)
    return [tuple(r) for r in session.execute(stmt)]


def _weather(session: Session, building_id: str, start: datetime, end: datetime) -> list[tuple[Any, ...]]:
    return [tuple(r) for r in forecasts.winning_weather(session, building_id=building_id, start=start, end=end)]


def _check(session: Session, building_id: str, rng: random.Random, what: str) -> None:
    session.rollback()  # read what is committed, in a fresh transaction
    assert _latest_table(session, building_id) == _reference_table(session, building_id), what
    for _ in range(3):
        a, b = sorted(rng.sample(range(-4, WINDOW + 8), 2))
        start, end = T0 + a * STEP, T0 + b * STEP
        assert _weather(session, building_id, start, end) == _reference_weather(session, building_id, start, end), (
            what, start, end)
    assert _weather(session, building_id, T0, T0 + 96 * STEP) == _reference_weather(
        session, building_id, T0, T0 + 96 * STEP)


def _changed(p: P, rng: random.Random) -> P:
    """The point with its temperature, its irradiance or both changed."""
    which = rng.choice(["temp", "solar", "both"])
    temp = round(rng.uniform(-10, 40), 2) if which != "solar" else p.outdoor_temp_c
    solar = round(rng.uniform(0, 900), 1) if which != "temp" else p.solar_w_m2
    return P(p.timestamp, temp, solar)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_random_posts_and_prunes_keep_forecast_latest_equal_to_the_winners_query(session: Session, seed: int) -> None:
    """Out-of-order issues over overlapping ranges, the same issue re-posted with changed values and subsets
    (and unchanged re-posts), retention prunes as the readings advance; another building's posts beside."""
    rng = random.Random(seed)
    building_id, other = _new_building(session), _new_building(session, "other")
    posted: dict[datetime, list[P]] = {}  # issued_at -> the last points posted with it
    latest_reading = 0  # step of the newest reading stored (0: none)
    for op in range(70):
        kind = rng.choices(["new", "repost", "prune", "other"], weights=[5, 3, 1, 1])[0]
        if kind == "repost" and not posted:
            kind = "new"
        if kind == "new":  # an issue at a random hour (earlier or later than the others), a random span
            issued = T0 + rng.randrange(0, 60) * H + rng.choice([0, 1]) * timedelta(minutes=30)
            first = rng.randrange(0, WINDOW)
            n = rng.randrange(1, 97)
            points = [P(T0 + (first + k) * STEP, round(rng.uniform(-10, 40), 2), round(rng.uniform(0, 900), 1))
                      for k in range(min(n, WINDOW + 8 - first))]
        elif kind == "repost":  # the same issued_at: a subset, some values changed, maybe a few new steps
            issued = rng.choice(sorted(posted))
            old = posted[issued]
            keep = rng.sample(old, rng.randrange(1, len(old) + 1))
            points = [_changed(p, rng) if rng.random() < 0.4 else p for p in keep]
            taken = {p.timestamp for p in points}
            points += [P(T0 + s * STEP, 5.0, 5.0) for s in rng.sample(range(WINDOW), 3)
                       if T0 + s * STEP not in taken]
            rng.shuffle(points)  # ts order of a post is the client's
        elif kind == "prune":  # readings advance; the next post prunes with a retention of a day or two
            latest_reading += rng.randrange(1, 96)
            session.add(Reading(building_id=building_id, ts=T0 + latest_reading * STEP, zone_temp_c=22.0,
                                outdoor_temp_c=20.0, solar_w_m2=0.0, occupancy=0.0, hvac_power_w=0.0,
                                supply_airflow_m3s=0.0))
            session.commit()
            issued = T0 + rng.randrange(0, 60) * H
            points = [P(T0 + (rng.randrange(0, WINDOW) + k) * STEP, 12.0, 0.0) for k in range(1)]
        else:
            forecasts.ingest(session, building_id=other, issued_at=T0 + rng.randrange(0, 60) * H,
                             points=[P(T0 + s * STEP, 1.0, 1.0) for s in range(rng.randrange(0, 50), 60)])
            _check(session, building_id, rng, f"op {op} (other building)")
            continue
        keep_days = rng.choice([1.0, 2.0]) if kind == "prune" else 0.0
        forecasts.ingest(session, building_id=building_id, issued_at=issued, points=points, keep_days=keep_days)
        merged = {p.timestamp: p for p in posted.get(issued, [])}
        merged.update({p.timestamp: p for p in points})
        posted[issued] = list(merged.values())
        _check(session, building_id, rng, f"op {op} ({kind})")
    assert _latest_table(session, other) == _reference_table(session, other)
    assert _latest_table(session, building_id), "the sequence should leave winners behind"


def test_a_late_older_issue_never_replaces_the_winner_and_a_corrected_repost_does(session: Session) -> None:
    building_id = _new_building(session)
    span = [T0 + k * STEP for k in range(1, 9)]
    forecasts.ingest(session, building_id=building_id, issued_at=T0 + H, points=[P(ts, 25.0, 1.0) for ts in span])
    forecasts.ingest(session, building_id=building_id, issued_at=T0, points=[P(ts, 20.0, 0.0) for ts in span])
    assert {r[2] for r in _latest_table(session, building_id)} == {25.0}
    corrected = [P(span[0], 26.0, 1.0)]
    forecasts.ingest(session, building_id=building_id, issued_at=T0 + H, points=corrected)  # a subset
    weather = _weather(session, building_id, T0, T0 + 3 * H)
    assert [w[1] for w in weather] == [26.0] + [25.0] * 7
    assert weather == _reference_weather(session, building_id, T0, T0 + 3 * H)


def test_deleting_a_building_removes_its_winners(session: Session, engine: Engine) -> None:
    gone, kept = _new_building(session, "gone"), _new_building(session, "kept")
    for b in (gone, kept):
        forecasts.ingest(session, building_id=b, issued_at=T0, points=[P(T0 + k * STEP, 20.0, 0.0) for k in range(1, 9)])
    session.execute(delete(Building).where(Building.id == gone))
    session.commit()
    assert _latest_table(session, gone) == [] and session.query(ForecastPoint).filter_by(building_id=gone).count() == 0
    assert len(_latest_table(session, kept)) == 8


def test_the_decision_read_searches_the_primary_key_by_range(session: Session, backend: str) -> None:
    """SQLite's plan for winning_weather: one search of forecast_latest's primary key (WITHOUT ROWID: the
    rows are in it) by the time range; no forecast_points, no sort."""
    if backend != "sqlite":
        pytest.skip("the query plan is checked on SQLite (Postgres picks a seq scan on a small table)")
    building_id = _new_building(session)
    compiled = forecasts._LATEST_WEATHER.compile(dialect=session.get_bind().dialect)
    params = compiled.construct_params({"building_id": building_id, "start": T0, "end": T0 + 24 * H})
    values = [params[k] for k in compiled.positiontup]
    values = [v.strftime("%Y-%m-%d %H:%M:%S.%f") if isinstance(v, datetime) else v for v in values]
    cursor = session.connection().connection.cursor()
    plan = [row[3] for row in cursor.execute("EXPLAIN QUERY PLAN " + str(compiled), values)]
    assert plan == ["SEARCH forecast_latest USING PRIMARY KEY (building_id=? AND ts>? AND ts<?)"], plan


def test_a_deadlock_is_retried_and_other_database_errors_are_not(session: Session, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    building_id = _new_building(session)
    real = forecasts._upsert
    calls: list[str] = []

    class Orig(Exception):
        def __init__(self, sqlstate: str) -> None:
            self.sqlstate = sqlstate

    def failing_once(sqlstate: str):  # type: ignore[no-untyped-def]
        def upsert(*args: Any) -> Any:
            calls.append(sqlstate)
            if len(calls) == 1:
                raise OperationalError("INSERT ...", {}, Orig(sqlstate))
            return real(*args)
        return upsert

    monkeypatch.setattr(forecasts, "_upsert", failing_once("40P01"))
    result = forecasts.ingest(session, building_id=building_id, issued_at=T0, points=[P(T0 + STEP, 20.0, 0.0)])
    assert result.inserted == 1 and calls == ["40P01", "40P01"]
    calls.clear()
    monkeypatch.setattr(forecasts, "_upsert", failing_once("53300"))  # too_many_connections: not a retry
    with pytest.raises(OperationalError):
        forecasts.ingest(session, building_id=building_id, issued_at=T0, points=[P(T0 + STEP, 20.0, 0.0)])
    assert calls == ["53300"]


# --- concurrency (Postgres: row locks; SQLite serialises writers with BEGIN IMMEDIATE) ---------------------------


def _concurrent_writers(engine: Engine, backend: str) -> tuple[Any, str]:
    """(a sessionmaker, a new building) for a test of concurrent writers: Postgres only."""
    if backend != "postgres":
        pytest.skip("Postgres: concurrent writers (SQLite has one writer)")
    maker = make_sessionmaker(engine)
    with maker() as s:
        return maker, _new_building(s)


def _issue(issued: datetime, temp: float, first: int = 1, n: int = 96) -> list[P]:
    return [P(issued + (first + k) * STEP, temp, 0.0) for k in range(n)]


@pytest.mark.parametrize("later_first", [True, False], ids=["later-issue-locks-first", "earlier-issue-locks-first"])
def test_overlapping_transactions_end_with_the_later_issue(engine: Engine, backend: str, later_first: bool) -> None:
    """Two issues of one building in two transactions held open at once: the second waits for the first
    (the building's forecast lock), and whichever commits first, the later issued_at wins every shared step."""
    if backend != "postgres":
        pytest.skip("Postgres: two write transactions at once (SQLite has one writer)")
    maker = make_sessionmaker(engine)
    with maker() as s:
        building_id = _new_building(s)
    early, late = T0, T0 + H
    first, second = ((late, 30.0), (early, 10.0)) if later_first else ((early, 10.0), (late, 30.0))
    s1, s2 = maker(), maker()
    try:
        forecasts._upsert(s1, ForecastPoint.__table__, building_id, first[0],  # type: ignore[arg-type]
                          {p.timestamp: (p.outdoor_temp_c, 0.0) for p in _issue(first[0], first[1])})
        done = threading.Event()

        def second_writer() -> None:
            forecasts._upsert(s2, ForecastPoint.__table__, building_id, second[0],  # type: ignore[arg-type]
                              {p.timestamp: (p.outdoor_temp_c, 0.0) for p in _issue(second[0], second[1])})
            s2.commit()
            done.set()

        t = threading.Thread(target=second_writer)
        t.start()
        time.sleep(0.3)
        assert not done.is_set(), "the second transaction should wait for the first (the building's forecast lock)"
        s1.commit()
        t.join(10)
        assert done.is_set()
    finally:
        s1.close()
        s2.close()
    with maker() as s:
        rows = _latest_table(s, building_id)
        assert rows == _reference_table(s, building_id)
        # early covers steps 1..96 after T0, late 5..100: 1..4 are early's, the 92 shared and the rest late's
        assert [r[0] for r in rows] == [T0 + k * STEP for k in range(1, 101)]
        assert {(r[1], r[2]) for r in rows[:4]} == {(early, 10.0)}
        assert {(r[1], r[2]) for r in rows[4:]} == {(late, 30.0)}


def test_concurrent_posts_from_two_threads_end_with_the_later_issue(engine: Engine, backend: str) -> None:
    """Rounds of two ingest() calls released together from two threads (each its own session), the earlier and
    the later issue of the same steps; after each round the later issued_at holds every step."""
    maker, building_id = _concurrent_writers(engine, backend)
    errors: list[BaseException] = []
    for r in range(12):
        base = T0 + r * 2 * H  # each round's issues are later than every earlier round's
        issues = [(base, 10.0 + r), (base + H, 30.0 + r)]
        random.Random(r).shuffle(issues)
        barrier = threading.Barrier(2)

        def post(issued: datetime, temp: float, base: datetime, barrier: threading.Barrier) -> None:
            try:
                with maker() as s:
                    barrier.wait(5)
                    forecasts.ingest(s, building_id=building_id, issued_at=issued, points=_issue(base, temp, n=96))
            except BaseException as exc:  # noqa: BLE001  (re-raised in the main thread)
                errors.append(exc)

        threads = [threading.Thread(target=post, args=(*issue, base, barrier)) for issue in issues]
        for t in threads:
            t.start()
        for t in threads:
            t.join(20)
        assert not errors, errors
        with maker() as s:
            weather = _weather(s, building_id, base + STEP, base + 97 * STEP)
            assert [w[1] for w in weather] == [30.0 + r] * 96, r
            assert _latest_table(s, building_id) == _reference_table(s, building_id)


def test_concurrent_posts_with_retention_do_not_deadlock(engine: Engine, backend: str,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    """Four threads post overlapping issues while readings advance, so each post also prunes: one post's
    retention deletes (both tables, in their scan order) once interleaved with another's upsert or prune
    and deadlocked. A building's forecast writes now queue on one lock: no attempt fails, and the winners
    stay exact."""
    maker, building_id = _concurrent_writers(engine, backend)
    failed: list[str] = []
    real_upsert = forecasts._upsert

    def counted_upsert(*args: Any, **kwargs: Any) -> Any:
        try:
            return real_upsert(*args, **kwargs)
        except Exception as exc:
            failed.append(f"{type(exc).__name__}: {getattr(getattr(exc, 'orig', None), 'sqlstate', None)}")
            raise

    monkeypatch.setattr(forecasts, "_upsert", counted_upsert)
    errors: list[BaseException] = []
    stop = time.monotonic() + 6.0
    step = iter(range(10**6))
    lock = threading.Lock()

    def client(k: int) -> None:
        rng = random.Random(k)
        try:
            with maker() as s:
                while time.monotonic() < stop:
                    with lock:
                        n = next(step)
                    if k == 0:  # readings advance a few hours at a time: every post's cutoff moves
                        s.add(Reading(building_id=building_id, ts=T0 + (96 + 4 * n) * STEP, zone_temp_c=22.0,
                                      outdoor_temp_c=20.0, solar_w_m2=0.0, occupancy=0.0, hvac_power_w=0.0,
                                      supply_airflow_m3s=0.0))
                        s.commit()
                    issued = T0 + rng.randrange(0, 4 * 96) * STEP
                    forecasts.ingest(s, building_id=building_id, issued_at=issued, keep_days=0.5,
                                     points=_issue(issued, 20.0 + rng.random(), n=96))
        except BaseException as exc:  # noqa: BLE001  (re-raised in the main thread)
            errors.append(exc)

    threads = [threading.Thread(target=client, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert not errors, errors
    assert next(step) > 40, "too few posts to have exercised the race"
    assert not failed, failed
    with maker() as s:
        assert _latest_table(s, building_id) == _reference_table(s, building_id)
