"""Forecasts on both backends: the latest issue wins per timestamp; issues are idempotent."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import UTC, datetime, timedelta

import pytest
from sqlalchemy.orm import Session

from service.domain import buildings, forecasts
from service.domain.errors import InvalidInputError
from service.domain.readings import IngestResult

T0 = datetime(2024, 6, 1, tzinfo=UTC)
H = timedelta(hours=1)


@dataclass(frozen=True)
class P:
    timestamp: datetime
    outdoor_temp_c: float
    solar_w_m2: float = 0.0


def issue(start: datetime, hours: int, temp: float) -> list[P]:
    return [P(start + timedelta(minutes=15 * i), temp) for i in range(4 * hours)]


@pytest.fixture
def building_id(session: Session) -> str:
    return buildings.create(session, name="b", timezone="UTC")[0].id


def test_latest_issue_wins_per_timestamp(session: Session, building_id: str) -> None:
    # Issue at 00:00 covers 00:00-06:00 at 20 C; issue at 02:00 covers 02:00-08:00 at 25 C.
    forecasts.ingest(session, building_id=building_id, issued_at=T0, points=issue(T0, 6, 20.0))
    forecasts.ingest(
        session, building_id=building_id, issued_at=T0 + 2 * H, points=issue(T0 + 2 * H, 6, 25.0)
    )
    got = forecasts.get_forecast(session, building_id=building_id, start=T0, end=T0 + 8 * H)
    assert [p.ts for p in got] == [T0 + timedelta(minutes=15 * i) for i in range(32)]
    assert [p.outdoor_temp_c for p in got] == [20.0] * 8 + [25.0] * 24
    assert {p.issued_at for p in got[8:]} == {T0 + 2 * H}


def test_as_of_replays_what_was_known(session: Session, building_id: str) -> None:
    forecasts.ingest(session, building_id=building_id, issued_at=T0, points=issue(T0, 4, 20.0))
    forecasts.ingest(session, building_id=building_id, issued_at=T0 + H, points=issue(T0, 4, 22.0))
    then = forecasts.get_forecast(
        session, building_id=building_id, start=T0, end=T0 + 4 * H, as_of=T0 + timedelta(minutes=30)
    )
    assert {p.outdoor_temp_c for p in then} == {20.0}
    now = forecasts.get_forecast(session, building_id=building_id, start=T0, end=T0 + 4 * H)
    assert {p.outdoor_temp_c for p in now} == {22.0}


def test_reposting_an_issue_is_idempotent_and_a_correction_updates(
    session: Session, building_id: str
) -> None:
    points = issue(T0, 1, 20.0)
    assert forecasts.ingest(session, building_id=building_id, issued_at=T0, points=points) == IngestResult(
        4, 0, 0
    )
    assert forecasts.ingest(session, building_id=building_id, issued_at=T0, points=points) == IngestResult(
        0, 0, 4
    )
    corrected = [P(points[0].timestamp, 21.0)] + points[1:]
    assert forecasts.ingest(session, building_id=building_id, issued_at=T0, points=corrected) == IngestResult(
        0, 1, 3
    )
    got = forecasts.get_forecast(session, building_id=building_id, start=T0, end=T0 + H)
    assert [p.outdoor_temp_c for p in got] == [21.0, 20.0, 20.0, 20.0]


def test_forecasts_are_per_building(session: Session, building_id: str) -> None:
    other = buildings.create(session, name="o", timezone="UTC")[0].id
    forecasts.ingest(session, building_id=other, issued_at=T0, points=issue(T0, 1, 30.0))
    assert forecasts.get_forecast(session, building_id=building_id, start=T0, end=T0 + H) == []


def test_bad_points_reject_the_issue(session: Session, building_id: str) -> None:
    points = issue(T0, 1, 20.0) + [P(T0, 21.0), P(T0 + timedelta(minutes=5), 20.0), P(T0 + 5 * H, 99.0)]
    with pytest.raises(InvalidInputError) as info:
        forecasts.ingest(session, building_id=building_id, issued_at=T0, points=points)
    assert [d.as_dict() for d in info.value.details] == [
        {"row": 4, "field": "timestamp", "reason": "duplicate timestamp in batch (same as row 0)"},
        {
            "row": 5,
            "field": "timestamp",
            "reason": "timestamp must be on the 15-minute grid (minute 00/15/30/45, zero seconds)",
        },
    ]
    with pytest.raises(InvalidInputError) as info:
        forecasts.ingest(session, building_id=building_id, issued_at=T0, points=[P(T0, 99.0)])
    assert [d.as_dict() for d in info.value.details] == [
        {"row": 0, "field": "outdoor_temp_c", "reason": "must be within [-60, 60]"}
    ]
    assert forecasts.get_forecast(session, building_id=building_id, start=T0, end=T0 + 6 * H) == []


def test_forecast_api_round_trip(client, make_building) -> None:  # type: ignore[no-untyped-def]
    b = make_building()
    url = b.url("/forecasts")
    early = {
        "issued_at": "2024-05-31T17:00:00-07:00",
        "points": [
            {"timestamp": (T0 + timedelta(minutes=15 * i)).isoformat(), "outdoor_temp_c": 20, "solar_w_m2": 0}
            for i in range(8)
        ],
    }
    late = {
        "issued_at": "2024-06-01T01:00:00Z",
        "points": [
            {
                "timestamp": (T0 + H + timedelta(minutes=15 * i)).isoformat(),
                "outdoor_temp_c": 24,
                "solar_w_m2": 10,
            }
            for i in range(8)
        ],
    }
    assert client.post(url, json=early, headers=b.headers).json() == {
        "inserted": 8,
        "updated": 0,
        "unchanged": 0,
    }
    assert client.post(url, json=late, headers=b.headers).json() == {
        "inserted": 8,
        "updated": 0,
        "unchanged": 0,
    }
    assert client.post(url, json=late, headers=b.headers).json() == {
        "inserted": 0,
        "updated": 0,
        "unchanged": 8,
    }
    got = client.get(
        url, params={"start": T0.isoformat(), "end": (T0 + 3 * H).isoformat()}, headers=b.headers
    ).json()
    assert [p["outdoor_temp_c"] for p in got["points"]] == [20] * 4 + [24] * 8
    assert got["points"][0] == {
        "timestamp": "2024-06-01T00:00:00Z",
        "outdoor_temp_c": 20.0,
        "solar_w_m2": 0.0,
        "issued_at": "2024-06-01T00:00:00Z",
    }


def test_forecast_api_validation(client, make_building) -> None:  # type: ignore[no-untyped-def]
    b = make_building()
    url = b.url("/forecasts")
    bad = {
        "issued_at": "2024-06-01T00:00:00",
        "points": [
            {"timestamp": "2024-06-01T00:00:00Z", "outdoor_temp_c": 20, "solar_w_m2": 2000, "wind": 3}
        ],
    }
    response = client.post(url, json=bad, headers=b.headers)
    assert response.status_code == 422
    assert [(d["row"], d["field"]) for d in response.json()["error"]["details"]] == [
        (None, "issued_at"),
        (0, "solar_w_m2"),
        (0, "wind"),
    ]
    response = client.get(
        url, params={"start": "2024-06-01T00:00:00Z", "end": "2024-09-01T00:00:00Z"}, headers=b.headers
    )
    assert response.status_code == 422 and response.json()["error"]["details"][0]["field"] == "end"


def test_winning_points_are_read_by_the_time_range_only(session: Session, building_id: str, backend: str) -> None:
    """Hourly issues of a day ahead pile up (212k points over a summer): the lookup of a horizon's winners
    must search the primary key by the time range on both sides of its join, never scan the building
    (a decision paid 48 ms on SQLite for that scan)."""
    for h in range(30):  # 30 hourly issues of 24 h each: 2880 points
        forecasts.ingest(session, building_id=building_id, issued_at=T0 + h * H,
                         points=issue(T0 + h * H, 24, 20.0 + h))
    start, end = T0 + 10 * H, T0 + 34 * H
    rows = forecasts.winning_weather(session, building_id=building_id, start=start, end=end)
    assert len(rows) == 96
    # a timestamp's winner is the latest issue that covers it: issue h covers [h, h + 24), so 10:00 is
    # issue 10's and 29:00 onwards issue 29's
    assert [r.outdoor_temp_c for r in rows[:4]] == [20.0 + 10] * 4
    assert [r.outdoor_temp_c for r in rows[-4:]] == [20.0 + 29] * 4
    assert rows == [(p.ts, p.outdoor_temp_c, p.solar_w_m2) for p in
                    forecasts.get_forecast(session, building_id=building_id, start=start, end=end)]
    if backend != "sqlite":
        return
    compiled = forecasts.winners_statement("sqlite", "weather", as_of=False).compile(dialect=session.get_bind().dialect)
    params = compiled.construct_params({"building_id": building_id, "start": start, "end": end})
    values = [params[k] for k in compiled.positiontup]
    values = [v.strftime("%Y-%m-%d %H:%M:%S.%f") if isinstance(v, datetime) else v for v in values]
    cursor = session.connection().connection.cursor()
    plan = [row[3] for row in cursor.execute("EXPLAIN QUERY PLAN " + str(compiled), values)]
    searches = [p for p in plan if "forecast_points" in p]
    assert len(searches) == 2 and all("ts>? AND ts<?" in p for p in searches), plan


def test_retention_prunes_points_older_than_the_latest_reading_minus_keep_days(
    session: Session, building_id: str
) -> None:
    from service.domain import readings as readings_domain
    from tests.conftest import readings_series

    day = timedelta(days=1)
    for d in range(6):  # daily issues of 24 h, days 0..5
        forecasts.ingest(session, building_id=building_id, issued_at=T0 + d * day, points=issue(T0 + d * day, 24, 20.0))
    # no readings yet: nothing to anchor on, nothing pruned
    forecasts.ingest(session, building_id=building_id, issued_at=T0 + 6 * day, points=issue(T0 + 6 * day, 24, 20.0),
                     keep_days=2)
    assert len(forecasts.get_forecast(session, building_id=building_id, start=T0, end=T0 + 7 * day)) == 7 * 96
    # readings up to day 5 00:00 (the anchor); a far-future issue must not move it
    from types import SimpleNamespace

    rows = [SimpleNamespace(**{**r, "timestamp": datetime.fromisoformat(r["timestamp"])})
            for r in readings_series(4 * 96, start=T0 + day + timedelta(minutes=15))]
    readings_domain.ingest(session, building_id=building_id, readings=rows)
    latest = T0 + day + 4 * 96 * timedelta(minutes=15)
    forecasts.ingest(session, building_id=building_id, issued_at=T0 + 400 * day,
                     points=issue(T0 + 400 * day, 1, 30.0), keep_days=2)
    left = forecasts.get_forecast(session, building_id=building_id, start=T0, end=T0 + 7 * day)
    assert left and min(p.ts for p in left) == latest - 2 * day  # exactly keep_days before the latest reading
    assert len(left) == (T0 + 7 * day - (latest - 2 * day)) // timedelta(minutes=15)
    # keep_days 0 keeps everything
    n = len(left)
    forecasts.ingest(session, building_id=building_id, issued_at=T0 + 401 * day, points=issue(T0 + 401 * day, 1, 30.0))
    assert len(forecasts.get_forecast(session, building_id=building_id, start=T0, end=T0 + 7 * day)) == n


def test_forecast_api_applies_the_default_retention(client, make_building) -> None:  # type: ignore[no-untyped-def]
    """MODNN_FORECAST_KEEP_DAYS (default 14) through POST: an issue 20 days before the latest reading
    is gone once the next issue is stored; one 10 days before stays."""
    from tests.conftest import readings_series

    b = make_building()
    url = b.url("/forecasts")

    def post_issue(at: datetime) -> None:
        points = [{"timestamp": (at + timedelta(minutes=15 * (i + 1))).isoformat(), "outdoor_temp_c": 20,
                   "solar_w_m2": 0} for i in range(4)]
        r = client.post(url, json={"issued_at": at.isoformat(), "points": points}, headers=b.headers)
        assert r.status_code == 200, r.text

    post_issue(T0 - timedelta(days=20))
    post_issue(T0 - timedelta(days=10))
    r = client.post(b.url("/readings"), json={"readings": readings_series(4, start=T0)}, headers=b.headers)
    assert r.status_code == 200, r.text
    post_issue(T0)

    def count(start: datetime) -> int:
        got = client.get(url, params={"start": start.isoformat(), "end": (start + timedelta(days=1)).isoformat()},
                         headers=b.headers)
        return len(got.json()["points"])

    assert count(T0 - timedelta(days=20)) == 0
    assert count(T0 - timedelta(days=10)) == 4
    assert count(T0) == 4
