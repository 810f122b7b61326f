"""Readings domain on both backends: counts, idempotency, order independence, batch rules, atomicity."""

from __future__ import annotations

import random
from dataclasses import dataclass, replace
from datetime import UTC, datetime, timedelta, timezone, tzinfo

import pytest
from sqlalchemy import select
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session

from service.domain import buildings, readings
from service.domain.errors import InvalidInputError
from service.storage.models import Reading

STEP = readings.STEP

T0 = datetime(2024, 6, 1, tzinfo=UTC)
NOW = datetime(2025, 1, 1, tzinfo=UTC)


@dataclass(frozen=True)
class R:
    timestamp: datetime
    zone_temp_c: float = 24.0
    outdoor_temp_c: float = 30.0
    solar_w_m2: float = 200.0
    occupancy: float = 1.0
    hvac_power_w: float = -2000.0
    supply_airflow_m3s: float = 0.1


def series(n: int, start: datetime = T0) -> list[R]:
    return [R(timestamp=start + timedelta(minutes=15 * i), zone_temp_c=20 + i / 100) for i in range(n)]


def table(session: Session, building_id: str) -> list[tuple[object, ...]]:
    rows = session.execute(
        select(
            Reading.ts,
            Reading.zone_temp_c,
            Reading.outdoor_temp_c,
            Reading.solar_w_m2,
            Reading.occupancy,
            Reading.hvac_power_w,
            Reading.supply_airflow_m3s,
        )
        .where(Reading.building_id == building_id)
        .order_by(Reading.ts)
    ).all()
    return [tuple(r) for r in rows]


@pytest.fixture
def building_id(session: Session) -> str:
    building, _ = buildings.create(session, name="b", timezone="UTC")
    return building.id


def ingest(session: Session, building_id: str, batch: list[R]) -> readings.IngestResult:
    return readings.ingest(session, building_id=building_id, readings=batch, now=NOW)


def test_insert_then_repeat_is_a_no_op(session: Session, building_id: str) -> None:
    batch = series(50)
    assert ingest(session, building_id, batch) == readings.IngestResult(inserted=50, updated=0, unchanged=0)
    before = table(session, building_id)
    assert ingest(session, building_id, batch) == readings.IngestResult(inserted=0, updated=0, unchanged=50)
    assert table(session, building_id) == before


def test_changed_reading_is_an_update(session: Session, building_id: str) -> None:
    batch = series(10)
    ingest(session, building_id, batch)
    changed = [replace(batch[3], zone_temp_c=25.5)] + batch[4:6] + series(2, start=T0 + timedelta(hours=10))
    assert ingest(session, building_id, changed) == readings.IngestResult(inserted=2, updated=1, unchanged=2)
    stored = dict((r[0], r[1]) for r in table(session, building_id))
    assert stored[batch[3].timestamp] == 25.5
    assert len(stored) == 12


def test_out_of_order_and_late_batches_end_in_the_same_table(session: Session, building_id: str) -> None:
    other, _ = buildings.create(session, name="other", timezone="UTC")
    batch = series(300)
    for i in range(0, 300, 100):
        ingest(session, building_id, batch[i : i + 100])
    shuffled = batch[:]
    random.Random(4).shuffle(shuffled)
    # The late chunk (earliest data) arrives last, each chunk internally shuffled.
    for chunk in (shuffled[100:200], shuffled[200:], shuffled[:100]):
        ingest(session, other.id, chunk)
    assert table(session, building_id) == table(session, other.id)


def test_sparse_batch_uses_exact_lookups(session: Session, building_id: str) -> None:
    # Far-apart timestamps take the IN-list path rather than the range scan; same semantics.
    sparse = [R(timestamp=T0 + timedelta(days=30 * i)) for i in range(5)]
    dense = series(20, start=T0 + timedelta(days=1))
    ingest(session, building_id, dense)
    assert ingest(session, building_id, sparse) == readings.IngestResult(inserted=5, updated=0, unchanged=0)
    assert ingest(session, building_id, sparse + dense[:3]) == readings.IngestResult(
        inserted=0, updated=0, unchanged=8
    )


def test_offsets_are_normalised_to_utc(session: Session, building_id: str) -> None:
    local = timezone(timedelta(hours=-7))
    ingest(session, building_id, [R(timestamp=datetime(2024, 6, 1, 15, 0, tzinfo=local))])
    result = ingest(session, building_id, [R(timestamp=datetime(2024, 6, 1, 22, 0, tzinfo=UTC))])
    assert result.unchanged == 1


@pytest.mark.parametrize(
    ("bad", "reason"),
    [
        (
            R(timestamp=T0 + timedelta(minutes=7)),
            "timestamp must be on the 15-minute grid (minute 00/15/30/45, zero seconds)",
        ),
        (
            R(timestamp=T0 + timedelta(seconds=1)),
            "timestamp must be on the 15-minute grid (minute 00/15/30/45, zero seconds)",
        ),
        (R(timestamp=datetime(2024, 6, 1, 1, 0)), "timestamp must be timezone-aware"),
        (R(timestamp=NOW + timedelta(hours=24, minutes=15)), "timestamp is too far in the future"),
        (R(timestamp=T0), "duplicate timestamp in batch (same as row 0)"),
    ],
)
def test_bad_timestamp_rejects_the_whole_batch(
    session: Session, building_id: str, bad: R, reason: str
) -> None:
    batch = series(3) + [bad]
    with pytest.raises(InvalidInputError) as info:
        ingest(session, building_id, batch)
    assert [d.as_dict() for d in info.value.details] == [{"row": 3, "field": "timestamp", "reason": reason}]
    assert table(session, building_id) == []


def test_max_past_rejects_older_rows_and_is_off_by_default(session: Session, building_id: str) -> None:
    limit = timedelta(days=400)
    edge, older, ancient = NOW - limit, NOW - limit - timedelta(minutes=15), datetime(1970, 1, 1, tzinfo=UTC)
    batch = [R(timestamp=edge), R(timestamp=older), R(timestamp=ancient)]
    with pytest.raises(InvalidInputError) as info:
        readings.ingest(session, building_id=building_id, readings=batch, now=NOW, max_past=limit)
    reason = "timestamp is more than 400 days before the server time (MODNN_MAX_PAST_DAYS)"
    assert [d.as_dict() for d in info.value.details] == [
        {"row": 1, "field": "timestamp", "reason": reason},
        {"row": 2, "field": "timestamp", "reason": reason},
    ]
    assert table(session, building_id) == []
    # Exactly max_past old is still in; without max_past (the default) even 1970 is.
    assert readings.ingest(session, building_id=building_id, readings=batch[:1], now=NOW, max_past=limit).inserted == 1
    assert ingest(session, building_id, batch[1:]).inserted == 2


@pytest.mark.parametrize(
    ("field", "value", "reason"),
    [
        ("zone_temp_c", float("nan"), "must be a finite number"),
        ("outdoor_temp_c", float("inf"), "must be a finite number"),
        ("solar_w_m2", -1.0, "must be within [0, 1500]"),
        ("occupancy", 1.5, "must be within [0, 1]"),
        ("hvac_power_w", 2e5, "must be within [-100000, 100000]"),
        ("supply_airflow_m3s", True, "must be a finite number"),
    ],
)
def test_bad_value_rejects_the_whole_batch(
    session: Session, building_id: str, field: str, value: object, reason: str
) -> None:
    batch = series(2)
    batch[1] = replace(batch[1], **{field: value})  # type: ignore[arg-type]
    with pytest.raises(InvalidInputError) as info:
        ingest(session, building_id, batch)
    assert [d.as_dict() for d in info.value.details] == [{"row": 1, "field": field, "reason": reason}]
    assert table(session, building_id) == []


def test_failure_mid_write_leaves_nothing(
    session: Session, building_id: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    from service.storage import bulk

    ingest(session, building_id, series(5))
    before = table(session, building_id)

    def failing_update(*args, **kwargs):  # type: ignore[no-untyped-def]
        raise OperationalError("UPDATE readings", {}, Exception("connection lost"))

    monkeypatch.setattr(bulk, "update_rows", failing_update)
    # New rows (inserted first) plus a changed row (the update fails after the insert ran).
    batch = [replace(series(5)[0], zone_temp_c=30.0)] + series(5, start=T0 + timedelta(days=1))
    with pytest.raises(OperationalError):
        ingest(session, building_id, batch)
    monkeypatch.undo()
    session.rollback()
    assert table(session, building_id) == before


def test_get_all_and_latest(session: Session, building_id: str) -> None:
    ingest(session, building_id, series(10)[::-1])
    got = readings.get_all(
        session, building_id=building_id, start=T0 + timedelta(hours=1), end=T0 + timedelta(hours=2)
    )
    assert [r.ts for r in got] == [T0 + timedelta(minutes=15 * i) for i in range(4, 8)]
    assert len(readings.get_all(session, building_id=building_id, limit=3)) == 3
    latest = readings.get_latest(session, building_id=building_id)
    assert latest is not None and latest.ts == T0 + timedelta(minutes=135)


def test_concurrent_overlapping_batches(engine, building_id: str) -> None:  # type: ignore[no-untyped-def]
    # SQLite: writers queue (BEGIN IMMEDIATE). Postgres: the loser of a race on a new
    # timestamp gets a unique violation, and the batch is retried against the winner's rows.
    import threading

    from service.storage.db import make_sessionmaker

    factory = make_sessionmaker(engine)
    batches = [series(200), series(200, start=T0 + timedelta(hours=25)), series(200), series(300)]
    barrier = threading.Barrier(len(batches))
    results: list[readings.IngestResult] = []
    errors: list[BaseException] = []

    def work(batch: list[R]) -> None:
        try:
            with factory() as s:
                barrier.wait()
                results.append(ingest(s, building_id, batch))
        except BaseException as exc:  # noqa: BLE001  (reported below)
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(b,)) for b in batches]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert errors == []
    with factory() as s:
        n = len(table(s, building_id))
    distinct = len({r.timestamp for b in batches for r in b})
    assert n == distinct
    assert sum(r.inserted for r in results) == distinct
    assert sum(r.inserted + r.unchanged + r.updated for r in results) == sum(len(b) for b in batches)


def _answer(stamps: list[datetime], **bounds: object) -> object:
    """check_timestamps' answer for ``stamps``: the UTC list, or the refusal's message and details."""
    try:
        out = readings.check_timestamps(stamps, **bounds)  # type: ignore[arg-type]
    except InvalidInputError as exc:
        return exc.message, [(d.row, d.field, d.reason) for d in exc.details]
    assert all(ts.tzinfo is UTC for ts in out)
    return out


def _row_by_row(stamps: list[datetime], **bounds: object) -> object:
    try:
        out = readings._check_row_by_row(stamps, past_reason="timestamp is too far in the past",
                                         latest_allowed=bounds.get("latest_allowed"),  # type: ignore[arg-type]
                                         earliest_allowed=bounds.get("earliest_allowed"))  # type: ignore[arg-type]
    except InvalidInputError as exc:
        return exc.message, [(d.row, d.field, d.reason) for d in exc.details]
    return out


class _NoOffset(tzinfo):
    """A tzinfo whose utcoffset is None: the datetime counts as naive."""

    def utcoffset(self, dt: datetime | None) -> None:
        return None


def test_the_whole_batch_check_answers_as_the_row_by_row_check() -> None:
    """The fast whole-batch check (a good batch) and the row-by-row one (which names bad rows) answer
    alike for good batches and for every kind of bad row, at exact bounds too."""
    rng = random.Random(7)
    t0 = datetime(2024, 6, 1, tzinfo=UTC)
    offsets = [UTC, timezone(timedelta(hours=-7)), timezone(timedelta(hours=5, minutes=45)),
               timezone(timedelta(seconds=30)), timezone(timedelta(microseconds=1)), timezone(timedelta(hours=14))]
    latest, earliest = t0 + timedelta(hours=30), t0 - timedelta(days=3)
    bad_kinds = ["naive", "no offset", "off grid", "microsecond", "second", "duplicate", "future", "past",
                 "at latest", "at earliest", "just past latest", "just before earliest"]
    for case in range(400):
        n = rng.randint(1, 40)
        stamps = [(t0 + STEP * rng.randint(-200, 110)).astimezone(rng.choice(offsets[:3])) for _ in range(n)]
        stamps = list({ts: None for ts in stamps})  # unique instants
        if case % 3:
            i, kind = rng.randrange(len(stamps)), rng.choice(bad_kinds)
            ts = stamps[i]
            stamps[i] = {
                "naive": ts.replace(tzinfo=None), "no offset": ts.replace(tzinfo=_NoOffset()),
                "off grid": ts + timedelta(minutes=7), "microsecond": ts + timedelta(microseconds=1),
                "second": ts.replace(tzinfo=rng.choice(offsets[3:5])), "duplicate": stamps[0],
                "future": latest + STEP, "past": earliest - STEP * 8, "at latest": latest, "at earliest": earliest,
                "just past latest": latest + timedelta(microseconds=1) if latest.microsecond else latest + STEP,
                "just before earliest": earliest - STEP,
            }[kind]
        for bounds in ({}, {"latest_allowed": latest, "earliest_allowed": earliest}):
            assert _answer(stamps, **bounds) == _row_by_row(stamps, **bounds), (case, stamps)
    assert _answer([]) == []
    # A good batch is answered by the whole-batch check, its instants at both bounds included.
    good = [earliest.astimezone(offsets[1]), latest.astimezone(offsets[2]), t0]
    assert readings._all_good(good, latest, earliest) == [earliest, latest, t0]


def test_created_and_updated_times_and_equal_values(session: Session, building_id: str) -> None:
    """created_at is the first write's, updated_at the last change's; a value equal to the stored one
    (-0.0 and 0.0 too) is no change, any other difference in any one value is (both backends)."""
    first = [replace(r, hvac_power_w=0.0) for r in series(8)]
    readings.ingest(session, building_id=building_id, readings=first, now=NOW)
    later = NOW + timedelta(hours=1)
    again = [replace(first[0], hvac_power_w=-0.0), *first[1:3],
             *(replace(r, **{f: getattr(r, f) - 1e-9}) for r, f in zip(first[3:8], readings.VALUE_FIELDS[1:], strict=False)),
             R(timestamp=T0 + timedelta(days=2))]
    assert readings.ingest(session, building_id=building_id, readings=again, now=later) == readings.IngestResult(
        inserted=1, updated=5, unchanged=3)
    times = {ts: (c, u) for ts, c, u in session.execute(
        select(Reading.ts, Reading.created_at, Reading.updated_at).where(Reading.building_id == building_id))}
    assert [times[r.timestamp] for r in first[:3]] == [(NOW, NOW)] * 3
    assert [times[r.timestamp] for r in first[3:]] == [(NOW, later)] * 5
    assert times[T0 + timedelta(days=2)] == (later, later)
