"""The service controller against a real local HTTP server that stalls and fails some steps."""

from __future__ import annotations

import json
from datetime import date, datetime, timedelta
from pathlib import Path

import pytest

from simulator_bridge.controllers import BaselineController, StepContext
from simulator_bridge.engine import SimulationResult, run_simulation

from .conftest import week_config
from .fake_service import Behaviour, FakeService, airflow_for

TZ = datetime.fromisoformat("2017-07-01T00:00:00-07:00").tzinfo
STEP = timedelta(minutes=15)


def t(text: str) -> str:
    """ISO timestamp of a Denver local time '2017-07-01 03:00'."""
    return datetime.fromisoformat(text).replace(tzinfo=TZ).isoformat()


def service_config(fake: FakeService, **overrides: object):
    values: dict[str, object] = {
        "controller": "service",
        "service_url": fake.url,
        "building_id": fake.building_id,
        "token": fake.token,
        "timeout_s": 0.25,
    }
    values.update(overrides)
    return week_config(**values)


STALL_READINGS = t("2017-07-01 05:30")
FAIL_READINGS = t("2017-07-01 03:00")
STALL_DECISION = {t("2017-07-01 08:15"), t("2017-07-02 14:45")}
FAIL_DECISION = t("2017-07-01 12:00")
DOWN_FROM = datetime(2017, 7, 1, 18, 0, tzinfo=TZ)
DOWN_UNTIL = datetime(2017, 7, 1, 20, 0, tzinfo=TZ)


@pytest.fixture(scope="module")
def flaky_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[SimulationResult, FakeService]:
    behaviour = Behaviour(
        stall_decision_at=set(STALL_DECISION),
        fail_decision_at={FAIL_DECISION},
        stall_readings_at={STALL_READINGS},
        fail_readings_at={FAIL_READINGS},
        down_from=DOWN_FROM,
        down_until=DOWN_UNTIL,
        stall_s=0.6,
        fallback_hours={4},
        training_run_at=t("2017-07-01 10:00"),  # ignored: no --wait-for-training
    )
    out = tmp_path_factory.mktemp("service_run")
    with FakeService(behaviour=behaviour) as fake:
        result = run_simulation(
            service_config(fake, out_dir=out, start=date(2017, 7, 1), end=date(2017, 7, 2))
        )
    return result, fake


def expected_local_steps() -> set[str]:
    down = {(DOWN_FROM + k * STEP).isoformat() for k in range(8)}
    return {STALL_READINGS, FAIL_READINGS, FAIL_DECISION, *STALL_DECISION, *down}


def test_the_run_completes_and_failed_steps_used_the_local_baseline(flaky_run) -> None:
    result, _ = flaky_run
    assert len(result.readings) == 2 * 96
    by_start = {s.interval_start: s for s in result.steps}
    local = {k for k, s in by_start.items() if s.source == "local-baseline"}
    assert local == expected_local_steps()
    fallback = {k for k, s in by_start.items() if s.source == "service-fallback"}
    assert fallback == {t(f"2017-07-0{d} 04:{m:02d}") for d in (1, 2) for m in (0, 15, 30, 45)}
    assert result.controller_counts == {
        "local-baseline": 13,
        "service-fallback": 8,
        "service-policy": 2 * 96 - 13 - 8,
    }
    assert result.kpis["controller_counts"] == result.controller_counts
    kinds = result.service_stats["failed_steps_by_kind"]
    assert kinds == {"timeout": 3, "http_503": 1 + 8, "http_500": 1}


def test_decisions_apply_to_the_interval_starting_at_at(flaky_run) -> None:
    result, fake = flaky_run
    readings = {r["timestamp"]: r for r in result.readings}
    baseline = BaselineController()
    previous_airflow = None
    for s in result.steps:
        at = datetime.fromisoformat(s.interval_start)
        reading = readings[(at + STEP).isoformat()]  # the reading of [at, at + 15 min)
        if s.source == "service-policy":
            assert s.supply_airflow_command_m3s == pytest.approx(airflow_for(at))
        elif s.source == "service-fallback":
            assert s.supply_airflow_command_m3s == 0.16
        else:
            ctx = StepContext(at, s.zone_temp_start_c, s.setpoint_c, s.occupied, previous_airflow or 0.0)
            assert s.supply_airflow_command_m3s == baseline.decide(ctx).supply_airflow_m3s
            assert "service unavailable" in s.reason
        assert reading["supply_airflow_m3s"] == pytest.approx(s.supply_airflow_command_m3s, abs=1e-4)
        previous_airflow = s.supply_airflow_command_m3s
    # Every control point asked for its decision (also the stalled and failed ones, except when
    # the readings post of the step had already failed).
    asked = set(fake.decision_requests)
    assert asked >= {s.interval_start for s in result.steps} - {STALL_READINGS, FAIL_READINGS} - {
        (DOWN_FROM + k * STEP).isoformat() for k in range(8)
    }


def test_every_reading_arrived_exactly_once(flaky_run) -> None:
    result, fake = flaky_run
    sent = [r["timestamp"] for r in result.readings]
    assert set(fake.stored) == set(sent)
    assert all(n == 1 for n in fake.stored.values()), {k: n for k, n in fake.stored.items() if n != 1}
    assert all(fake.readings[r["timestamp"]] == r for r in result.readings)
    stats = result.service_stats
    assert stats["readings_sent"] == len(sent) and stats["readings_unsent"] == 0
    # After the outage: the newest reading as a probe, then the 8 held back, oldest first.
    assert max(fake.batch_sizes) == 8
    kpis = json.loads(Path(result.files["kpis"]).read_text())
    assert kpis["service"]["readings_unsent"] == 0


def test_forecasts_cover_the_next_24_hours_from_the_weather_file(flaky_run) -> None:
    result, fake = flaky_run
    readings = {r["timestamp"]: r for r in result.readings}
    issued = [datetime.fromisoformat(f["issued_at"]) for f in fake.forecasts]
    assert issued == sorted(issued)
    for f, at in zip(fake.forecasts, issued, strict=True):
        stamps = [datetime.fromisoformat(p["timestamp"]) for p in f["points"]]
        assert len(stamps) == 96
        assert stamps[0] == at + STEP and stamps[-1] == at + 96 * STEP
        assert all(b - a == STEP for a, b in zip(stamps, stamps[1:], strict=False))
        assert set(f["points"][0]) == {"timestamp", "outdoor_temp_c", "solar_w_m2"}
        for p in f["points"]:
            r = readings.get(p["timestamp"])
            if r is not None and p["timestamp"] > t("2017-07-01 01:00"):
                assert p["outdoor_temp_c"] == pytest.approx(r["outdoor_temp_c"], abs=0.01)
    hours = {(a.date(), a.hour) for a in issued}
    # Hourly, except during the outage; the 03:00 one went out although its step failed (the forecast
    # goes first, the step's readings with the decision's request after it).
    assert t("2017-07-01 03:00") in {a.isoformat() for a in issued}
    assert (date(2017, 7, 1), 18) not in hours and (date(2017, 7, 1), 19) not in hours
    assert len(issued) == 48 - 2
    assert issued[0].isoformat() == t("2017-07-01 00:00")


def test_keep_alive_connections(flaky_run) -> None:
    _, fake = flaky_run
    # One connection, plus one new connection after each of the 3 timeouts (httpx drops it).
    assert fake.connections <= 1 + 3 + 1
    assert fake.training_polls == 0  # training_run reported, but the bridge was not asked to wait


def test_training_wait_hook_pauses_the_simulation() -> None:
    training_step = t("2017-07-01 06:00")
    messages: list[str] = []
    with FakeService(behaviour=Behaviour(training_run_at=training_step, training_polls_running=2)) as fake:
        result = run_simulation(
            service_config(
                fake,
                start=date(2017, 7, 1),
                end=date(2017, 7, 1),
                wait_for_training=True,
                progress_message=messages.append,
            )
        )
    assert fake.training_polls == 3  # running, running, succeeded
    assert result.service_stats["training_waits"] == 1
    assert any("succeeded" in m for m in messages), messages
    # Nothing else happened between the decision request with the readings of 06:00 and the last
    # poll: the simulated building waited for the model, then asked for the decision again.
    log = [(method, path.split("?")[0].rsplit("/", 1)[-1], status) for _, method, path, status in fake.log]
    polls = [i for i, entry in enumerate(log) if entry[0] == "GET" and entry[1] == "7"]
    assert len(polls) == 3 and polls == list(range(polls[0], polls[0] + 3))
    assert log[polls[0] - 1][:2] == ("POST", "decision")
    assert log[polls[-1] + 1][:2] == ("GET", "decision")
    first, last = fake.log[polls[0]][0], fake.log[polls[-1]][0]
    assert last - first >= 2 * 0.5 - 0.05  # polled every 0.5 s
    assert result.controller_counts == {"service-policy": 96}


def test_wrong_token_means_local_baseline_every_step_and_nothing_lost() -> None:
    with FakeService() as fake:
        result = run_simulation(
            service_config(fake, token="wrong", start=date(2017, 7, 1), end=date(2017, 7, 1))
        )
    assert result.controller_counts == {"local-baseline": 96}
    assert result.service_stats["failed_steps_by_kind"] == {"http_401": 96}
    assert result.service_stats["readings_unsent"] == 96
    assert result.service_stats["final_flush_attempts"] == 1  # a refused token is not retried for a minute
    assert not fake.stored


def test_service_not_listening_never_stops_the_simulation() -> None:
    result = run_simulation(
        week_config(
            controller="service",
            service_url="http://127.0.0.1:9",  # discard port: nothing listens
            building_id="b1",
            token="x",
            start=date(2017, 7, 1),
            end=date(2017, 7, 1),
            flush_timeout_s=0.5,
        )
    )
    assert result.controller_counts == {"local-baseline": 96}
    assert result.service_stats["failed_steps_by_kind"] == {"connect": 96}
    # The end retried for the 0.5 s budget (0, 0.25 and 0.5 s); no out_dir, so no spool to keep them.
    stats = result.service_stats
    assert (stats["final_flush_attempts"], stats["readings_unsent"], stats["spool"]) == (3, 96, None)


def test_a_long_outage_is_replayed_in_batches_of_at_most_1000() -> None:
    behaviour = Behaviour(down_all=True)

    def progress(event: dict) -> None:
        # The service comes back once the bridge has simulated July 1-11 without it.
        if event["day"] >= date(2017, 7, 11):
            behaviour.down_all = False

    with FakeService(behaviour=behaviour) as fake:
        result = run_simulation(
            service_config(fake, start=date(2017, 7, 1), end=date(2017, 7, 12), progress=progress)
        )
    assert len(result.readings) == 12 * 96
    assert max(fake.batch_sizes) == 1000  # 11 days = 1056 readings: a probe of 1, then 1000, then the rest
    assert len(fake.stored) == 12 * 96 and all(n == 1 for n in fake.stored.values())
    counts = result.controller_counts
    assert counts["local-baseline"] == 11 * 96 + 1  # July 12 00:00 is decided before the service is back
    assert counts["service-policy"] == 96 - 1
    # During the outage each step probed with one reading, not with the whole buffer; then the
    # probe that succeeded and the backlog in two batches, the newest 1000 with the decision's request.
    sizes = fake.batch_sizes
    i = sizes.index(1000)
    assert sizes[i - 1] == 11 * 96 - 1000  # 1057 buffered at July 12 00:15, minus the probe
    assert set(sizes[: i - 1] + sizes[i + 1 :]) == {1}
