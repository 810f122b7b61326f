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
    for b in ("b1", "b2", "b1", "b3", "b1", "b2"):  # b2 is the least recently used when b3 arrives
        controller, why = cache.champion(None, b)
        assert controller is not None, why
    assert loads == [1, 2, 3, 2]
