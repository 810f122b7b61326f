"""The end of a run without EnergyPlus: the final flush's backoff, the spool file and replay, on fakes.

The service is an httpx.MockTransport whose answers a test switches; the clock and the sleeps are
fake, so a 60 s budget takes no time. tests/bridge/test_outage_processes.py does the same with a
real `modnn serve` that is SIGKILLed and the real bridge processes.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from datetime import datetime, timedelta, timezone
from pathlib import Path

import httpx
import pytest

from gateway.spool import Spool, encode
from simulator_bridge.controllers import BaselineController
from simulator_bridge.service_client import Backoff, ServiceClient, ServiceController, replay

TZ = timezone(timedelta(hours=-7))
T0 = datetime(2017, 7, 1, 0, 15, tzinfo=TZ)
BUILDING = "b-1"


def reading(k: int) -> dict:
    return {
        "timestamp": (T0 + timedelta(minutes=15 * k)).isoformat(),
        "zone_temp_c": 25.0 + 0.01 * k,
        "outdoor_temp_c": 30.0,
        "solar_w_m2": 500.0,
        "occupancy": 1.0,
        "hvac_power_w": -1000.0,
        "supply_airflow_m3s": 0.08,
    }


class FakeClock:
    """time.monotonic and time.sleep in one: sleeping advances the clock."""

    def __init__(self) -> None:
        self.now = 0.0
        self.sleeps: list[float] = []

    def __call__(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.sleeps.append(seconds)
        self.now += seconds


class Service:
    """Answers readings posts: down (connection refused) until `up`, then stores like the real one (upsert)."""

    def __init__(self, *, up: bool = True, status_when_down: int | None = None) -> None:
        self.up = up
        self.status_when_down = status_when_down  # None: connection refused
        self.stored: dict[str, dict] = {}
        self.posted: list[list[str]] = []  # timestamps of every accepted batch, in arrival order
        self.attempts = 0
        self.on_attempt: Callable[[int], None] | None = None

    def __call__(self, request: httpx.Request) -> httpx.Response:
        self.attempts += 1
        if self.on_attempt is not None:
            self.on_attempt(self.attempts)
        if not self.up:
            if self.status_when_down is None:
                raise httpx.ConnectError("refused")
            return httpx.Response(self.status_when_down, json={"error": {"code": "x", "message": "", "details": []}})
        batch = json.loads(request.content)["readings"]
        inserted = sum(1 for r in batch if r["timestamp"] not in self.stored)
        for r in batch:
            self.stored[r["timestamp"]] = r
        self.posted.append([r["timestamp"] for r in batch])
        # The service's answer to a re-post: 200 with the rows counted as unchanged.
        return httpx.Response(200, json={"inserted": inserted, "updated": 0, "unchanged": len(batch) - inserted,
                                         "training_run": None})


def make_controller(
    service: Service, clock: FakeClock, *, spool: Spool | None = None, total_s: float = 60.0, batch_size: int = 1000
) -> ServiceController:
    client = ServiceClient("http://svc", BUILDING, "tok", transport=httpx.MockTransport(service))
    return ServiceController(
        client, weather=None, baseline=BaselineController(), batch_size=batch_size,
        flush_backoff=Backoff(total_s=total_s), spool=spool, sleep=clock.sleep, clock=clock,
    )


def test_the_backoff_doubles_from_a_quarter_second_up_to_ten() -> None:
    delays = Backoff().delays()
    assert [next(delays) for _ in range(9)] == [0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 10.0, 10.0, 10.0]


def test_the_final_flush_waits_for_a_service_that_comes_back_and_sends_in_order(tmp_path: Path) -> None:
    service, clock = Service(up=False), FakeClock()
    service.on_attempt = lambda n: setattr(service, "up", service.up or clock.now >= 3.0)  # back after 3 s
    spool = Spool(tmp_path / "unsent_readings.jsonl")
    ctl = make_controller(service, clock, spool=spool, batch_size=100)
    for k in range(220):
        ctl.on_reading(reading(k))
    ctl._healthy = False  # the run's last steps failed: the end starts with a probe
    ctl.close()
    assert clock.sleeps == [0.25, 0.5, 1.0, 2.0]  # attempts at 0, 0.25, 0.75, 1.75, 3.75 s
    assert ctl.flush_attempts == 5 and not ctl.buffer
    sent = [ts for batch in service.posted for ts in batch]
    assert sent == [reading(k)["timestamp"] for k in range(220)]  # the oldest as the probe, then in order
    assert [len(b) for b in service.posted] == [1, 100, 100, 19]
    assert not spool.path.exists()
    stats = ctl.stats()
    assert (stats["readings_sent"], stats["readings_unsent"], stats["readings_spooled"]) == (220, 0, 0)


def test_a_service_that_never_comes_back_gets_the_readings_spooled_in_order(tmp_path: Path) -> None:
    service, clock = Service(up=False, status_when_down=503), FakeClock()
    spool = Spool(tmp_path / "unsent_readings.jsonl")
    ctl = make_controller(service, clock, spool=spool, total_s=5.0)
    for k in range(30):
        ctl.on_reading(reading(k))
    ctl.close()
    # 0.25 + 0.5 + 1 + 2 = 3.75 s, then the 1.25 s left: attempts at 0, .25, .75, 1.75, 3.75, 5 s.
    assert clock.sleeps == [0.25, 0.5, 1.0, 2.0, 1.25] and ctl.flush_attempts == 6
    lines = spool.path.read_text().splitlines()
    assert lines == [encode(BUILDING, reading(k)) for k in range(30)]
    stats = ctl.stats()
    assert (stats["readings_unsent"], stats["readings_spooled"], stats["spool"]) == (30, 30, str(spool.path))


def test_a_zero_budget_is_one_attempt(tmp_path: Path) -> None:
    service, clock = Service(up=False), FakeClock()
    ctl = make_controller(service, clock, spool=Spool(tmp_path / "s.jsonl"), total_s=0.0)
    ctl.on_reading(reading(0))
    ctl.close()
    assert (ctl.flush_attempts, clock.sleeps, ctl.readings_spooled) == (1, [], 1)


@pytest.mark.parametrize("status", [401, 403])
def test_a_refused_token_ends_the_flush_at_once(tmp_path: Path, status: int) -> None:
    service, clock = Service(up=False, status_when_down=status), FakeClock()
    ctl = make_controller(service, clock, spool=Spool(tmp_path / "s.jsonl"))
    ctl.on_reading(reading(0))
    ctl.close()
    assert (ctl.flush_attempts, clock.sleeps, ctl.readings_spooled) == (1, [], 1)


def test_a_re_posted_reading_counts_as_delivered() -> None:
    service, clock = Service(), FakeClock()
    ctl = make_controller(service, clock)
    service.stored[reading(0)["timestamp"]] = reading(0)  # already stored: the answer was lost last time
    ctl.on_reading(reading(0))
    ctl.on_reading(reading(1))
    ctl.close()
    assert ctl.readings_sent == 2 and not ctl.buffer and ctl.flush_attempts == 1


def test_nothing_to_send_means_no_request_and_no_spool(tmp_path: Path) -> None:
    service, clock = Service(up=False), FakeClock()
    ctl = make_controller(service, clock, spool=Spool(tmp_path / "s.jsonl"))
    ctl.close()
    assert service.attempts == 0 and ctl.flush_attempts == 0 and not (tmp_path / "s.jsonl").exists()


def test_the_next_run_sends_the_spool_first_and_empties_it(tmp_path: Path) -> None:
    spool = Spool(tmp_path / "unsent_readings.jsonl")
    spool.append(BUILDING, [reading(k) for k in range(5)])
    spool.append("other", [reading(0)])
    service, clock = Service(), FakeClock()
    ctl = make_controller(service, clock, spool=spool)
    assert ctl.load_spool() == 5
    ctl.on_reading(reading(5))  # the new run's first reading goes after the spooled ones
    ctl._flush()
    assert service.posted == [[reading(k)["timestamp"] for k in range(6)]]
    ctl.close()
    assert [(e.building_id, e.reading) for e in spool.read()] == [("other", reading(0))]
    assert ctl.stats()["readings_from_spool"] == 5


def test_a_run_that_cannot_send_the_spool_keeps_it_once(tmp_path: Path) -> None:
    spool = Spool(tmp_path / "unsent_readings.jsonl")
    spool.append(BUILDING, [reading(k) for k in range(3)])
    ctl = make_controller(Service(up=False), FakeClock(), spool=spool, total_s=1.0)
    ctl.load_spool()
    ctl.on_reading(reading(3))
    ctl.close()
    assert [e.reading for e in spool.read()] == [reading(k) for k in range(4)]  # not 0, 1, 2, 0, 1, 2, 3


def test_the_spool_skips_a_torn_last_line_and_appends_after_it(tmp_path: Path) -> None:
    spool = Spool(tmp_path / "unsent_readings.jsonl")
    spool.append(BUILDING, [reading(0), reading(1)])
    with open(spool.path, "a") as fh:
        fh.write(encode(BUILDING, reading(2))[:40])  # a crash in the middle of an append
    assert [e.reading for e in spool.read()] == [reading(0), reading(1)]
    spool.append(BUILDING, [reading(3)])
    assert [e.reading for e in spool.read()] == [reading(0), reading(1), reading(3)]


def test_update_removes_each_given_line_once_and_deletes_an_empty_spool(tmp_path: Path) -> None:
    spool = Spool(tmp_path / "unsent_readings.jsonl")
    spool.append(BUILDING, [reading(0), reading(1), reading(0)])
    first = encode(BUILDING, reading(0))
    assert spool.update(remove=[first]) == 2
    assert [e.reading for e in spool.read()] == [reading(1), reading(0)]
    assert spool.update(remove=[e.line for e in spool.read()]) == 0
    assert not spool.path.exists()


def test_replay_delivers_what_it_can_and_keeps_the_rest_in_order(tmp_path: Path) -> None:
    spool = Spool(tmp_path / "unsent_readings.jsonl")
    spool.append(BUILDING, [reading(k) for k in range(250)])
    spool.append("other", [reading(0)])
    service, clock = Service(), FakeClock()
    # The service takes two batches of 100, then goes away for good.
    service.on_attempt = lambda n: setattr(service, "up", n <= 2)
    client = ServiceClient("http://svc", BUILDING, "tok", transport=httpx.MockTransport(service))
    result = replay(spool, client, backoff=Backoff(total_s=2.0), batch_size=100, sleep=clock.sleep, clock=clock)
    assert (result.taken, result.delivered, result.unsent, result.other_buildings) == (250, 200, 50, 1)
    left = spool.read()
    assert [e.reading for e in left if e.building_id == BUILDING] == [reading(k) for k in range(200, 250)]
    assert [e.building_id for e in left] == ["other"] + [BUILDING] * 50  # the other building's line stays

    service.up, service.on_attempt = True, None
    client = ServiceClient("http://svc", BUILDING, "tok", transport=httpx.MockTransport(service))
    again = replay(spool, client, sleep=clock.sleep, clock=clock)
    assert (again.taken, again.delivered, again.unsent) == (50, 50, 0)
    assert sorted(service.stored) == [reading(k)["timestamp"] for k in range(250)]
    assert [e.building_id for e in spool.read()] == ["other"]
