"""Dashboard endpoints without a browser: the public page and assets, the admin overview and series.

Run on SQLite and Postgres (the ``db_url`` fixture); the page itself is tested in a real
Chromium by ``test_browser.py``.
"""

from __future__ import annotations

import re
from datetime import UTC, datetime, timedelta
from typing import Any

import pytest
from sqlalchemy.orm import Session

from service.dashboard.views import bucket_seconds
from service.domain import buildings
from service.storage.models import Decision, ModelVersion
from tests.conftest import T0, readings_series


@pytest.fixture
def building(make_building):  # type: ignore[no-untyped-def]
    return make_building(name="overview house")


def post_readings(client, building, rows: list[dict[str, Any]]) -> None:  # type: ignore[no-untyped-def]
    for i in range(0, len(rows), 1000):
        r = client.post(
            building.url("/readings"), json={"readings": rows[i : i + 1000]}, headers=building.headers
        )
        assert r.status_code == 200, r.text


def add_decisions(
    session: Session, building_id: str, starts: list[datetime], source: str, served_at: datetime
) -> None:
    for ts in starts:
        session.add(
            Decision(
                building_id=building_id,
                ts=ts,
                served_at=served_at,
                source=source,
                model_version=1 if source == "policy" else None,
                supply_airflow_m3s=0.08,
                setpoint_c=24.0,
                hvac_power_w=-1100.0,
                reason="test",
            )
        )
    session.commit()


def add_champion(session: Session, building_id: str, version: int = 3) -> None:
    session.add(
        ModelVersion(
            building_id=building_id,
            version=version,
            kind="modnn",
            data_start=T0,
            data_end=T0 + timedelta(days=14),
            data_digest="0" * 64,
            config={},
            metrics={"mae_c": 0.5},
            history=[],
            gate={"passed": True, "checks": []},
            status="champion",
            artifact=b"not a real checkpoint",
        )
    )
    session.commit()


# --- page and assets ------------------------------------------------------------------------------


def test_page_is_public_static_html_with_a_strict_policy(client) -> None:  # type: ignore[no-untyped-def]
    r = client.get("/dashboard")
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("text/html")
    csp = r.headers["content-security-policy"]
    for directive in ("default-src 'none'", "script-src 'self'", "connect-src 'self'", "form-action 'none'"):
        assert directive in csp
    assert r.headers["referrer-policy"] == "no-referrer"
    # Every asset comes from the service itself, under a content-versioned URL.
    refs = re.findall(r'(?:src|href)="([^"]+)"', r.text)
    assert refs and all(
        ref.startswith("/dashboard/assets/") or ref.startswith("#") or ref == "data:," for ref in refs
    )
    assert any("plotly.min.js?v=" in ref for ref in refs)
    # The token input has no name, so no form submission could carry it into a URL.
    token_input = re.search(r'<input id="token"[^>]*>', r.text)
    assert token_input is not None and "name=" not in token_input.group(0)


def test_the_script_fetches_nothing_from_elsewhere_and_keeps_the_token_in_session_storage(client) -> None:  # type: ignore[no-untyped-def]
    js = client.get("/dashboard/assets/dashboard.js").text
    assert not re.search(r"https?://", js)
    assert "sessionStorage" in js and "localStorage" not in js
    assert "Authorization: `Bearer ${token}`" in js
    assert ".innerHTML" not in js and "insertAdjacentHTML" not in js  # data goes in as text only


def test_the_control_settings_dialog_has_every_setting_and_leaves_validation_to_the_service(client) -> None:  # type: ignore[no-untyped-def]
    html = client.get("/dashboard").text
    form = re.search(r'<form id="control-form"[^>]*>', html)
    assert form is not None and "novalidate" in form.group(0)  # the service's 422 is what the operator sees
    for name in buildings.CONTROL_FIELDS:
        assert re.search(rf'<(input|select) id="control-{name}"', html), f"no dashboard input for {name}"
    options = re.findall(r'<option value="([a-z]+)">', html[html.index('id="control-mode"'):])
    assert tuple(options[: len(buildings.CONTROL_MODES)]) == buildings.CONTROL_MODES
    js = client.get("/dashboard/assets/dashboard.js").text
    assert "/control`" in js and "method: 'PUT'" in js and "d.field}: ${d.reason}" in js


def test_plotly_is_served_gzipped_and_cacheable(client) -> None:  # type: ignore[no-untyped-def]
    r = client.get("/dashboard/assets/plotly.min.js", headers={"Accept-Encoding": "gzip"})
    assert r.status_code == 200
    assert r.headers["content-encoding"] == "gzip"
    assert int(r.headers["content-length"]) < 2_000_000  # ~4.8 MB of JavaScript, ~1.4 MB on the wire
    assert r.content.startswith(b"/**\n* plotly.js")  # the client decoded it
    etag = r.headers["etag"]
    again = client.get("/dashboard/assets/plotly.min.js", headers={"If-None-Match": etag})
    assert again.status_code == 304


def test_only_listed_assets_are_served(client) -> None:  # type: ignore[no-untyped-def]
    for name in ("index.html", "..%2Fviews.py", "nope.js"):
        r = client.get(f"/dashboard/assets/{name}")
        assert r.status_code == 404
        assert r.json()["error"]["code"] == "not_found"


# --- overview -------------------------------------------------------------------------------------


def test_overview_needs_the_admin_token(client, building) -> None:  # type: ignore[no-untyped-def]
    assert client.get("/v1/dashboard/buildings").status_code == 401
    r = client.get("/v1/dashboard/buildings", headers=building.headers)
    assert r.status_code == 403
    assert r.json()["error"]["code"] == "forbidden"
    assert (
        client.get(f"/v1/dashboard/buildings/{building.id}/series", headers=building.headers).status_code
        == 403
    )


def test_overview_reports_status_champion_reading_age_and_recent_decisions(  # type: ignore[no-untyped-def]
    client, make_building, admin_headers, session
) -> None:
    empty = make_building(name="empty")
    live = make_building(name="live")
    now = datetime.now(UTC)
    last = datetime.fromtimestamp(int(now.timestamp()) // 900 * 900, UTC) - timedelta(minutes=15)
    post_readings(client, live, readings_series(8, start=last - timedelta(minutes=15 * 7)))
    starts = [last - timedelta(minutes=15 * i) for i in range(5)]
    add_decisions(session, live.id, starts[:3], "policy", served_at=now - timedelta(hours=1))
    add_decisions(session, live.id, starts[3:4], "fallback", served_at=now - timedelta(hours=2))
    add_decisions(session, live.id, starts[4:], "fallback", served_at=now - timedelta(days=2))  # too old

    body = client.get("/v1/dashboard/buildings", headers=admin_headers).json()
    rows = {b["name"]: b for b in body["buildings"]}
    assert rows["empty"]["status"] == "no_data"
    assert rows["empty"]["last_reading_at"] is None and rows["empty"]["last_reading_age_s"] is None
    assert rows["empty"]["decisions_last_day"] == {"policy": 0, "fallback": 0}
    assert rows["live"]["status"] == "no_champion"
    assert rows["live"]["decisions_last_day"] == {"policy": 3, "fallback": 1}
    assert 0 < rows["live"]["last_reading_age_s"] < 1800 + 60
    assert datetime.fromisoformat(rows["live"]["last_reading_at"]) == last

    add_champion(session, live.id, version=3)
    rows = {
        b["name"]: b for b in client.get("/v1/dashboard/buildings", headers=admin_headers).json()["buildings"]
    }
    assert rows["live"]["champion_version"] == 3
    assert rows["live"]["status"] == "ok"
    assert rows["empty"]["champion_version"] is None
    assert empty.id in {b["id"] for b in body["buildings"]}


def test_a_champion_with_old_readings_is_stale(client, building, admin_headers, session) -> None:  # type: ignore[no-untyped-def]
    post_readings(client, building, readings_series(4))  # June 2024
    add_champion(session, building.id)
    (row,) = client.get("/v1/dashboard/buildings", headers=admin_headers).json()["buildings"]
    assert row["status"] == "stale"
    assert row["last_reading_age_s"] > 86400


# --- series ---------------------------------------------------------------------------------------


def test_bucket_width_is_the_smallest_grid_multiple_within_max_points() -> None:
    assert bucket_seconds(timedelta(days=1), 600) == 900  # 96 steps fit
    assert bucket_seconds(timedelta(days=1), 96) == 900
    assert bucket_seconds(timedelta(days=1), 95) == 1800
    assert bucket_seconds(timedelta(days=92), 600) == 900 * 15  # a summer: 8832 steps -> 589 buckets
    assert bucket_seconds(timedelta(minutes=5), 10) == 900


def test_series_buckets_a_summer_into_at_most_max_points(client, building, admin_headers) -> None:  # type: ignore[no-untyped-def]
    rows = readings_series(92 * 96)
    post_readings(client, building, rows)
    start, end = T0, T0 + timedelta(days=92)
    r = client.get(
        building.url("/series").replace("/v1/buildings", "/v1/dashboard/buildings"),
        params={"start": start.isoformat(), "end": end.isoformat(), "max_points": 600},
        headers=admin_headers,
    )
    assert r.status_code == 200, r.text
    s = r.json()
    assert s["bucket_s"] == 900 * 15
    assert s["raw_readings"] == len(rows)
    assert len(r.content) < 150_000  # ~100 KB of JSON for a summer, whatever its length
    readings = s["readings"]
    assert 0 < len(readings["t"]) <= 600
    assert sum(readings["n"]) == len(rows)
    assert {len(v) for v in readings.values()} == {len(readings["t"])}
    # The first bucket is the first 15 readings: mean time, mean / min / max values.
    first = rows[:15]
    temps = [x["zone_temp_c"] for x in first]
    assert readings["n"][0] == 15
    assert readings["zone_temp_c"][0] == pytest.approx(sum(temps) / 15)
    assert readings["zone_temp_c_min"][0] == min(temps) and readings["zone_temp_c_max"][0] == max(temps)
    assert readings["hvac_power_w"][0] == pytest.approx(sum(x["hvac_power_w"] for x in first) / 15)
    assert datetime.fromisoformat(readings["t"][0]) == T0 + timedelta(minutes=15 * 7)


def test_series_comfort_band_follows_occupancy_and_decisions_are_counted_by_source(  # type: ignore[no-untyped-def]
    client, building, admin_headers, session
) -> None:
    occupied = readings_series(4, occupancy=1.0)
    empty = readings_series(4, start=T0 + timedelta(hours=1), occupancy=0.0)
    post_readings(client, building, occupied + empty)
    add_decisions(
        session, building.id, [T0 + timedelta(minutes=15 * i) for i in range(3)], "policy", datetime.now(UTC)
    )
    add_decisions(session, building.id, [T0 + timedelta(hours=1)], "fallback", datetime.now(UTC))
    s = client.get(
        f"/v1/dashboard/buildings/{building.id}/series",
        params={"start": T0.isoformat(), "end": (T0 + timedelta(hours=10)).isoformat(), "max_points": 10},
        headers=admin_headers,
    ).json()
    assert s["bucket_s"] == 3600
    assert s["readings"]["comfort_upper_c"] == [24.0, 32.0]  # building defaults: occupied / unoccupied
    assert s["readings"]["comfort_lower_c"] == [18.0, 18.0]
    d = s["decisions"]
    assert d["n"] == [3, 1]
    assert d["policy_count"] == [3, 0] and d["fallback_count"] == [0, 1]
    assert d["hvac_power_w"] == [-1100.0, -1100.0]


def test_series_defaults_to_the_last_week_of_data(client, building, admin_headers) -> None:  # type: ignore[no-untyped-def]
    rows = readings_series(14 * 96)
    post_readings(client, building, rows)
    s = client.get(f"/v1/dashboard/buildings/{building.id}/series", headers=admin_headers).json()
    last = datetime.fromisoformat(rows[-1]["timestamp"])
    assert datetime.fromisoformat(s["end"]) == last + timedelta(minutes=15)
    assert datetime.fromisoformat(s["start"]) == last + timedelta(minutes=15) - timedelta(days=7)
    assert s["raw_readings"] == 7 * 96


def test_series_rejects_bad_periods_and_unknown_buildings(client, building, admin_headers) -> None:  # type: ignore[no-untyped-def]
    url = f"/v1/dashboard/buildings/{building.id}/series"
    backwards = client.get(
        url, params={"start": T0.isoformat(), "end": T0.isoformat()}, headers=admin_headers
    )
    assert backwards.status_code == 422
    assert backwards.json()["error"]["details"] == [
        {"row": None, "field": "start", "reason": "must be before end"}
    ]
    too_long = client.get(
        url,
        params={"start": T0.isoformat(), "end": (T0 + timedelta(days=401)).isoformat()},
        headers=admin_headers,
    )
    assert too_long.status_code == 422
    assert client.get(url, params={"max_points": 5}, headers=admin_headers).status_code == 422
    missing = client.get("/v1/dashboard/buildings/nope/series", headers=admin_headers)
    assert missing.status_code == 404
    assert missing.json()["error"]["code"] == "not_found"
