"""The process's champion cache holds MODNN_CHAMPION_CACHE_SIZE loaded control laws (least recently used dropped)."""

from __future__ import annotations

from service.api.app import create_app
from service.domain.decisions import Controller


def test_the_champion_cache_keeps_modnn_champion_cache_size_controllers(settings_factory, engine) -> None:
    app = create_app(settings_factory(champion_cache_size=2), engine=engine)
    cache = app.state.champions
    loads: list[int] = []
    building = {"b1": (1, 1), "b2": (2, 1), "b3": (3, 1)}
    cache._lookup = lambda _session, building_id: building[building_id]

    def loader(mv_id: int) -> Controller:
        loads.append(mv_id)
        return Controller(version=1, history_steps=48, horizon_steps=96, plan=lambda _i: None)

    cache._loader = loader
    cache._first_wait_s = 1.0  # the app's cache does not wait for a load; this instant one is waited for
    for b in ("b1", "b2", "b1", "b3", "b1", "b2"):  # b2 is the least recently used when b3 arrives
        controller, why = cache.champion(None, b)
        assert controller is not None, why
    assert loads == [1, 2, 3, 2]


def _add_version(session, building_id: str, version: int, status: str, policy_artifact: bytes | None) -> int:
    from service.storage.models import ModelVersion
    from tests.conftest import T0

    mv = ModelVersion(building_id=building_id, version=version, kind="modnn", data_start=T0, data_end=T0,
                      data_digest="0" * 64, config={}, metrics={}, history=[], gate={"passed": True}, status=status,
                      artifact=b"", policy_artifact=policy_artifact)
    session.add(mv)
    session.commit()
    return mv.id


def test_the_registry_champion_is_read_with_the_readings(client, make_building, app, engine, monkeypatch) -> None:
    """The app's cache (registry lookup): the champion row comes with the readings query, no query of its own;
    no champion -> no_champion, a champion -> its control law, a promotion -> the new version next decision."""
    from datetime import timedelta

    from sqlalchemy import event
    from sqlalchemy.orm import Session

    from service.domain import decisions
    from tests.conftest import T0, readings_series
    from tests.decisions.test_serving import _policy

    cache = app.state.champions
    assert cache.reads_registry
    lookups = []
    real_lookup = cache._lookup
    cache._lookup = lambda s, b: lookups.append(b) or real_lookup(s, b)
    statements: list[str] = []
    import threading

    def listen(*a) -> None:  # (conn, cursor, statement, ...) of the decisions, not the background refresh
        if threading.current_thread().name != "modnn-champion-refresh":
            statements.append(a[2])

    b = make_building()
    rows = readings_series(96, start=T0 + timedelta(minutes=15))
    assert client.post(b.url("/readings"), json={"readings": rows}, headers=b.headers).status_code == 200
    at = (T0 + timedelta(days=1)).isoformat()

    def decide():
        statements.clear()
        event.listen(engine, "before_cursor_execute", listen)
        try:
            r = client.get(b.url("/decision"), params={"at": at}, headers=b.headers)
        finally:
            event.remove(engine, "before_cursor_execute", listen)
        assert r.status_code == 200, r.text
        return r.json()

    assert decide()["reason"].startswith("no_champion")
    artifact = _policy().to_bytes()
    with Session(engine) as s:
        v1 = _add_version(s, b.id, 1, "champion", artifact)
    import time

    deadline = time.monotonic() + 60.0
    while True:  # the first decision starts the load in the background; the others answer model_loading
        body = decide()
        if body["source"] == "policy" or time.monotonic() > deadline:
            break
        time.sleep(0.05)
    assert body["source"] == "policy" and body["model_version"] == 1, body["reason"]
    decide()  # steady state: the champion is loaded
    assert lookups == []  # never a separate champion query
    reads = [st for st in statements if "FROM readings" in st and "model_versions" in st]
    assert len(reads) == 1 and "forecast_latest" in reads[0], statements
    others = [st for st in statements if st is not reads[0]]
    assert not any("model_versions" in st or "forecast_latest" in st or "forecast_points" in st for st in others), others
    with Session(engine) as s:  # a promotion (by another replica, say): the next decision serves v2
        from service.storage.db import begin_write
        from service.storage.models import ModelVersion

        begin_write(s)  # it reads, then writes: take the lock first (the decision recorder writes meanwhile)
        s.get(ModelVersion, v1).status = "retired"
        s.commit()
        _add_version(s, b.id, 2, "champion", artifact)
    deadline = time.monotonic() + 60.0
    while True:
        body = decide()
        if body["model_version"] == 2 or time.monotonic() > deadline:
            break
        time.sleep(0.05)
    assert body["source"] == "policy" and body["model_version"] == 2, body["reason"]
    assert decisions.champion_ref is real_lookup


def _slow_loader(load_s: float, loads: list[int]):
    import time

    def loader(mv_id: int) -> Controller:
        loads.append(mv_id)
        time.sleep(load_s)
        return Controller(version=mv_id, history_steps=48, horizon_steps=96, plan=lambda _i: None)

    return loader


def test_while_a_champion_loads_every_other_decision_hears_model_loading_at_once() -> None:
    """The decision that starts a load waits at most first_wait_s; the others do not wait at all."""
    import time

    from service.domain.decisions import ChampionCache

    loads: list[int] = []
    cache = ChampionCache(lookup=lambda _s, _b: (7, 3), loader=_slow_loader(0.4, loads), first_wait_s=0.05)
    waits = []
    for _ in range(5):
        started = time.monotonic()
        controller, why = cache.champion(None, "b", wait_s=10.0)
        waits.append(time.monotonic() - started)
        assert controller is None and why.startswith("model_loading: champion v3"), why
    assert 0.04 <= waits[0] < 0.2, waits  # the first waited its short share
    assert max(waits[1:]) < 0.02, waits  # the rest answered at once
    time.sleep(0.5)
    controller, why = cache.champion(None, "b", wait_s=0.0)
    assert controller is not None and controller.version == 7, why
    assert loads == [7]  # one load, however many decisions asked


def test_a_load_quicker_than_the_first_wait_is_served_by_the_decision_that_started_it() -> None:
    from service.domain.decisions import ChampionCache

    cache = ChampionCache(lookup=lambda _s, _b: (7, 3), loader=_slow_loader(0.0, []), first_wait_s=1.0)
    controller, why = cache.champion(None, "b", wait_s=1.0)
    assert controller is not None, why


def test_refresh_loads_the_new_champion_of_a_building_that_asks_for_decisions() -> None:
    """A promotion (the lookup's answer changes) is loaded by refresh, before any decision asks;
    buildings that never asked, or asked longer than watch_s ago, are not loaded."""
    import time

    from service.domain.decisions import ChampionCache

    champion = {"b1": (1, 1), "b2": (2, 1)}
    loads: list[int] = []
    cache = ChampionCache(lookup=lambda _s, b: champion[b], loader=_slow_loader(0.0, loads), first_wait_s=1.0)
    assert cache.champion(None, "b1")[0] is not None
    assert cache.refresh(None) == []  # nothing new
    champion["b1"] = (11, 2)  # promoted
    champion["b2"] = (12, 2)  # never asked: not watched
    assert cache.refresh(None) == [11]
    deadline = time.monotonic() + 2.0
    while cache._entries.get(11) is None and time.monotonic() < deadline:
        time.sleep(0.01)
    controller, why = cache.champion(None, "b1", wait_s=0.0)
    assert controller is not None and controller.version == 11, why
    assert loads == [1, 11]
    cache._watch_s = 0.0  # b1's last decision is now too long ago
    champion["b1"] = (21, 3)
    assert cache.refresh(None) == [] and cache.watched() == []
