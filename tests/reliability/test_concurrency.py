"""Eight clients against one real ``modnn serve`` (its in-process scheduler and training worker), on
each backend, for ``MODNN_CONCURRENCY_S`` seconds (default 60), longer (at most 2.5 times) until
two training runs have committed under the load.

The clients mix what a deployment sees at once: gateways posting readings (new intervals, and
re-posts of batches already sent) and forecasts and asking for decisions, an admin rotating a
gateway token, queueing training runs, promoting and rolling back versions, and reading the
registry. Training runs commit their versions in the middle of it: tiny training, an open gate,
and the data trigger on (first training after the house's 10 days, then every day of new
readings; the clients post weeks of them), so a run is queued again as soon as the previous one
finishes. The first run (v1) finishes before the clients start, so there is a champion to switch
from once the next run commits. A sampler thread reads the champions and active runs every 0.25 s.

Expected (docs/reliability.md, "Concurrency"):

- no 5xx at all (409 for a second active run, a promotion of the champion, a rollback with nothing
  to roll back to are answers, not failures);
- every reading a 200 accepted is stored exactly once;
- the registry's invariants: at most one champion and one active run per building (at the end and
  in every sample); every version a run created is in the registry, and the audit log holds every
  promotion and rollback answered 200;
- the load did what it claims: at least one run succeeded inside the load window (its
  ``finished_at`` between the clients' start and stop), and at least ``MIN_SWITCHES`` promotions
  and ``MIN_SWITCHES`` rollbacks answered 200.
"""

from __future__ import annotations

import json
import os
import random
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import httpx
import pytest
from sqlalchemy import Connection, create_engine, func, select

from service.storage import migrate
from service.storage.models import ModelAuditEntry, ModelVersion, Reading, TrainingRun
from tests.conftest import ADMIN_TOKEN, _create_postgres_database, _drop_postgres_database, reading
from tests.db_sampler import DbSampler
from tests.procs import ServeProcess, around_traceback
from tests.scale.test_replicas import _create_building, _records, deployment_env

ADMIN = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
DURATION_S = float(os.environ.get("MODNN_CONCURRENCY_S", "60"))
CLIENTS = 8
# Measured on 2 cores (docs/reliability.md, "Concurrency"): well above this on both backends.
MIN_SWITCHES = 3
# Past DURATION_S the clients go on (up to MAX_DURATION_S) until WANT_RUNS runs committed under
# them: a run takes ~40 s under this load on 2 busy cores, and a slower machine still gets its runs.
WANT_RUNS = 2
MAX_DURATION_S = 2.5 * DURATION_S


class Load:
    """What the clients did and saw (shared; appends are atomic under the GIL)."""

    def __init__(self) -> None:
        self.statuses: Counter[tuple[str, int]] = Counter()
        self.server_errors: list[str] = []
        self.accepted: list[str] = []  # reading timestamps answered 200
        self.promoted = 0
        self.rolled_back = 0

    def saw(self, op: str, r: httpx.Response) -> httpx.Response:
        self.statuses[(op, r.status_code)] += 1
        if r.status_code >= 500:
            self.server_errors.append(f"{op} {r.status_code} {r.text[:300]}")
        return r


class RegistrySampler(DbSampler):
    """Counts every building's champions and active runs every 0.25 s (keeps the samples above one),
    and the runs that succeeded since ``since`` (naive UTC)."""

    def __init__(self, url: str, since: datetime) -> None:
        super().__init__(url, every_s=0.25)
        self.since = since
        self.committed = 0
        self.violations: list[tuple[str, str, int]] = []

    def sample(self, conn: Connection) -> None:
        champions = conn.execute(select(ModelVersion.building_id, func.count()).where(
            ModelVersion.status == "champion").group_by(ModelVersion.building_id)).all()
        active = conn.execute(select(TrainingRun.building_id, func.count()).where(
            TrainingRun.status.in_(["queued", "running"])).group_by(TrainingRun.building_id)).all()
        finished = conn.execute(select(TrainingRun.finished_at).where(TrainingRun.status == "succeeded")).all()
        self.committed = sum(_utc(f) >= self.since for (f,) in finished)
        self.violations += [("champions", b, n) for b, n in champions if n > 1]
        self.violations += [("active runs", b, n) for b, n in active if n > 1]


def _client_loop(base: str, k: int, house: dict[str, Any], spare: dict[str, Any], load: Load, stop: threading.Event) -> None:
    rng = random.Random(k)
    start = datetime.fromisoformat(house["at"]) + timedelta(minutes=15)
    sent: list[list[dict[str, Any]]] = []
    n = 0
    with httpx.Client(base_url=base, timeout=60.0) as http:
        while not stop.is_set():
            op = rng.choices(
                ["readings", "repost", "forecast", "decision", "rotate", "train", "promote", "rollback", "models"],
                weights=[30, 8, 10, 30, 3, 3, 4, 3, 9],
            )[0]
            b = f"/v1/buildings/{house['id']}"
            if op == "readings":  # 4 new intervals of this client's own (client k owns slots k mod 8)
                rows = [reading(start + timedelta(minutes=15 * (CLIENTS * (n + i) + k))) for i in range(4)]
                n += 4
                r = load.saw(op, http.post(f"{b}/readings", json={"readings": rows}, headers=house["headers"]))
                if r.status_code == 200:
                    load.accepted.extend(x["timestamp"] for x in rows)
                    sent.append(rows)
            elif op == "repost" and sent:  # the same batch again (a gateway that missed the answer)
                load.saw(op, http.post(f"{b}/readings", json={"readings": rng.choice(sent)}, headers=house["headers"]))
            elif op == "forecast":
                issued = start + timedelta(minutes=15 * rng.randrange(0, 200))
                points = [{"timestamp": (issued + timedelta(minutes=15 * (i + 1))).isoformat(),
                           "outdoor_temp_c": 25.0 + rng.random(), "solar_w_m2": 300.0 * rng.random()} for i in range(96)]
                load.saw(op, http.post(f"{b}/forecasts", json={"issued_at": issued.isoformat(), "points": points},
                                       headers=house["headers"]))
            elif op == "decision":
                load.saw(op, http.get(f"{b}/decision", params={"at": house["at"]}, headers=house["headers"]))
            elif op == "rotate":  # the spare building's token: the house's gateway keeps its own
                load.saw(op, http.post(f"/v1/buildings/{spare['id']}/gateway-token", headers=ADMIN))
            elif op == "train":
                load.saw(op, http.post(f"{b}/training-runs", json={"kinds": ["modnn"]}, headers=ADMIN))
            elif op == "promote":
                versions = http.get(f"{b}/models", headers=ADMIN).json().get("models", [])
                candidates = [m["version"] for m in versions if m["status"] in ("candidate", "retired")]
                if candidates:
                    r = load.saw(op, http.post(f"{b}/models/{rng.choice(candidates)}/promote",
                                               json={"reason": f"client {k}"}, headers=ADMIN))
                    load.promoted += r.status_code == 200
            elif op == "rollback":
                r = load.saw(op, http.post(f"{b}/rollback", json={"reason": f"client {k}"}, headers=ADMIN))
                load.rolled_back += r.status_code == 200
            elif op == "models":
                load.saw(op, http.get(f"{b}/models", headers=ADMIN))


def _utc(ts: datetime) -> datetime:
    """A stored or posted time as naive UTC (SQLite stores naive UTC, Postgres answers aware)."""
    return ts.astimezone(UTC).replace(tzinfo=None) if ts.tzinfo is not None else ts


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def database(request: Any, tmp_path: Path, _postgres_checked: Callable[[], None]) -> Iterator[str]:
    """A fresh database of the backend, migrated to head."""
    if request.param == "sqlite":
        url, remove = f"sqlite:///{tmp_path / 'concurrency.db'}", None
    else:
        _postgres_checked()
        url = _create_postgres_database()
        remove = _drop_postgres_database
    try:
        migrate.upgrade(url)
        yield url
    finally:
        if remove is not None:
            remove(url)


def _create_house(http: httpx.Client, records: list[dict[str, Any]]) -> dict[str, Any]:
    """The loaded building: its 10 days of readings fire the data trigger (the first run)."""
    r = http.post("/v1/buildings", json={"name": "concurrency house", "timezone": "Etc/GMT+7"}, headers=ADMIN)
    assert r.status_code == 201, r.text
    b = r.json()
    gw = {"Authorization": f"Bearer {b['gateway_token']}"}
    posted = http.post(f"/v1/buildings/{b['id']}/readings", json={"readings": records}, headers=gw)
    assert posted.status_code == 200, posted.text
    run = posted.json()["training_run"]
    assert run is not None, posted.json()  # data-triggered
    return {"id": b["id"], "headers": gw, "at": records[-1]["timestamp"], "first_run": run["id"]}


def _wait_run(http: httpx.Client, run_id: str, timeout_s: float = 120.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        run = http.get(f"/v1/training-runs/{run_id}", headers=ADMIN).json()
        if run["status"] in ("succeeded", "failed"):
            return dict(run)
        time.sleep(0.2)
    raise AssertionError(f"run {run_id} not finished in {timeout_s} s: {run}")


def test_eight_clients_and_training_get_no_5xx_and_lose_nothing(database: str, tmp_path: Path) -> None:
    url = database
    backend = url.split(":", 1)[0]
    env = deployment_env(url)
    env["MODNN_SCHEDULER_IN_PROCESS"] = "true"  # the embedded default: the worker commits inside serve
    env["MODNN_DECISION_BUDGET_MS"] = "500"
    # The data trigger on: a first run at the house's 10 days, then one per day of new readings,
    # i.e. back to back while the clients post.
    env["MODNN_FIRST_TRAINING_DAYS"] = "10"
    env["MODNN_RETRAIN_EVERY_DAYS"] = "1"
    env["MODNN_MODEL_KEEP_ARTIFACTS"] = "0"  # every version stays promotable
    # Tinier than TINY_TRAINING (1 epoch, sparser windows, fewer probe windows), and the next run's
    # child started ahead (its imports done): runs of seconds, several during the load on 2 cores.
    training = {"train_stride": 8, "val_stride": 16, "test_stride": 8, "test_fraction": 0.1, "mmd_max_points": 300,
                "jacobian_windows": 2, "jacobian_steps": 4, "probe_windows": 8,
                "model": {"hidden_size": 8, "latent_size": 4, "lstm_hidden_size": 8}}
    env.update(MODNN_TRAINING_PRESTART="true", MODNN_TRAINING_MAX_EPOCHS="1", MODNN_TRAINING_MAX_SECONDS="3",
               MODNN_TRAINING_CONFIG=json.dumps(training), MODNN_POLICY_MAX_EPOCHS="1",
               MODNN_POLICY_MAX_SECONDS="2", MODNN_POLICY_CONFIG=json.dumps({"hidden_size": 16, "n_augment": 0,
                                                                             "stride": 16, "eval_days": 1}))
    load, stop = Load(), threading.Event()
    with ServeProcess(env, tmp_path / "serve.log", extra_args=["--no-migrate"], ready_path="/readyz",
                      log_level="info") as api:
        with httpx.Client(base_url=api.base, timeout=60.0) as http:
            spare = _create_building(http, "spare house", _records(seed=8)[:96])  # 1 day: no trigger
            house = _create_house(http, _records(seed=7))
            first = _wait_run(http, house["first_run"])  # v1 before the load: a champion to switch from
            assert first["status"] == "succeeded", first
        time.sleep(5.0)  # the next run's prestarted child through its imports (~3 s idle)
        threads = [threading.Thread(target=_client_loop, args=(api.base, k, house, spare, load, stop), daemon=True)
                   for k in range(CLIENTS)]
        load_start = datetime.now(UTC).replace(tzinfo=None)
        sampler = RegistrySampler(url, since=load_start)
        started = time.monotonic()
        sampler.start()
        for t in threads:
            t.start()
        while (time.monotonic() - started < DURATION_S
               or (sampler.committed < WANT_RUNS and time.monotonic() - started < MAX_DURATION_S)):
            time.sleep(0.25)
        stop.set()
        for t in threads:
            t.join(120)
        elapsed = time.monotonic() - started
        load_end = datetime.now(UTC).replace(tzinfo=None)
        sampler.stop()
        log = api.log()
    summary = {f"{op} {status}": n for (op, status), n in sorted(load.statuses.items())}

    engine = create_engine(url)
    try:
        with engine.connect() as conn:
            stored = Counter(_utc(ts) for (ts,) in conn.execute(select(Reading.ts).where(Reading.building_id == house["id"])))
            champions = conn.execute(select(ModelVersion.building_id, func.count()).where(
                ModelVersion.status == "champion").group_by(ModelVersion.building_id)).all()
            active = conn.execute(select(TrainingRun.building_id, func.count()).where(
                TrainingRun.status.in_(["queued", "running"])).group_by(TrainingRun.building_id)).all()
            versions = {v for (v,) in conn.execute(select(ModelVersion.version).where(ModelVersion.building_id == house["id"]))}
            runs = conn.execute(select(TrainingRun.status, TrainingRun.trigger, TrainingRun.finished_at,
                                       TrainingRun.result).where(TrainingRun.building_id == house["id"])).all()
            audit = Counter(a for (a,) in conn.execute(select(ModelAuditEntry.action).where(
                ModelAuditEntry.building_id == house["id"])))
    finally:
        engine.dispose()
    succeeded = [r for r in runs if r.status == "succeeded"]
    made = {v for r in succeeded for v in (r.result or {}).get("versions", [])}
    in_window = [r for r in succeeded if r.finished_at is not None and load_start <= _utc(r.finished_at) <= load_end]
    print(f"\n{backend}: {sum(load.statuses.values())} requests in {elapsed:.0f} s: {summary}; "
          f"runs {Counter((r.trigger, r.status) for r in runs)}, {len(in_window)} succeeded during the load; "
          f"versions {len(versions)}; promotions/rollbacks 200: {load.promoted}/{load.rolled_back}; "
          f"{sampler.samples} samples")
    assert not load.server_errors, (load.server_errors[:10], log[-3000:])
    assert "Traceback" not in log, around_traceback(log)
    assert load.statuses[("readings", 200)] > 0 and load.statuses[("decision", 200)] > 0, summary

    accepted = {_utc(datetime.fromisoformat(t)) for t in load.accepted}
    assert max(stored.values()) == 1  # once each
    missing = [t for t in accepted if t not in stored]
    assert not missing, missing[:5]
    assert all(n == 1 for _, n in champions), champions
    assert all(n == 1 for _, n in active), active
    assert sampler.samples > 0 and not sampler.violations, sampler.violations[:10]
    assert made and made <= versions, (made, versions)
    assert in_window, (runs, load_start, load_end, log[-3000:])
    assert load.promoted >= MIN_SWITCHES and load.rolled_back >= MIN_SWITCHES, (load.promoted, load.rolled_back, summary)
    assert audit["promote"] >= load.promoted and audit["rollback"] >= load.rolled_back, (audit, load.promoted)
