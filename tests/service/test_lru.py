"""The shared LRU map of the per-process caches (gateway rows, champions, typical days, model views)."""

from __future__ import annotations

import threading

import pytest

from service.domain.decisions import GatewayBuildings, TypicalDayCache
from service.domain.lru import LRU
from service.domain.model_views import ModelCache


def test_the_least_recently_used_goes_first_and_a_hit_counts_as_use() -> None:
    lru: LRU[str, int] = LRU(2)
    lru.put("a", 1)
    lru.put("b", 2)
    assert lru.get("a") == 1  # a is now the most recent: b goes when c comes
    lru.put("c", 3)
    assert (lru.get("a"), lru.get("b"), lru.get("c"), len(lru)) == (1, None, 3, 2)
    lru.put("a", 10)  # a replaced value is used too
    lru.put("d", 4)
    assert (lru.get("a"), lru.get("c"), lru.get("d")) == (10, None, 4)
    lru.drop("a")
    lru.drop("never there")
    assert (lru.get("a"), len(lru)) == (None, 1)
    with pytest.raises(ValueError, match="max_entries must be positive"):
        LRU(0)


def test_concurrent_use_keeps_the_bound() -> None:
    lru: LRU[int, int] = LRU(50)

    def work(base: int) -> None:
        for i in range(2000):
            lru.put(base + i % 80, i)
            lru.get(base + (i * 7) % 80)

    threads = [threading.Thread(target=work, args=(k * 1000,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(lru) == 50


def test_the_caches_are_bounded_by_their_size() -> None:
    gateways = GatewayBuildings(max_entries=2)
    for k in range(3):
        gateways.put(f"hash-{k}", object())
    assert gateways.get("hash-0") is None and gateways.get("hash-2") is not None
    gateways.drop("hash-2")
    assert gateways.get("hash-2") is None
    cache = ModelCache(size=1)
    cache.put(("b", 1), object())  # type: ignore[arg-type]
    cache.put(("b", 2), object())  # type: ignore[arg-type]
    assert cache.get(("b", 1)) is None and len(cache) == 1
    assert TypicalDayCache(max_entries=3)._entries.max_entries == 3
