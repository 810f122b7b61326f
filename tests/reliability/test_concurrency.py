"""Eight clients against one real ``modnn serve`` (its in-process scheduler and training worker), on
each backend, for ``MODNN_CONCURRENCY_S`` seconds (default 60).

The clients mix what a deployment sees at once: gateways posting readings (new intervals, and
re-posts of batches already sent) and forecasts and asking for decisions, an admin rotating a
gateway token, queueing training runs, promoting and rolling back versions, and reading the
registry. Training runs commit their versions in the middle of it (tiny training, an open gate).

Expected (docs/reliability.md, "Concurrency"):

- no 5xx at all (409 for a second active run, a promotion of the champion, a rollback with nothing
  to roll back to are answers, not failures);
- every reading a 200 accepted is stored exactly once;
- the registry's invariants: at most one champion and one active run per building; every version a
  run created is in the registry, and the audit log holds every promotion and rollback answered 200.
"""

from __future__ import annotations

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
from sqlalchemy import create_engine, func, select

from service.storage import migrate
from service.storage.models import ModelAuditEntry, ModelVersion, Reading, TrainingRun
from tests.conftest import ADMIN_TOKEN, _create_postgres_database, _drop_postgres_database, reading
from tests.procs import ServeProcess
from tests.scale.test_replicas import _create_building, _records, deployment_env

ADMIN = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
DURATION_S = float(os.environ.get("MODNN_CONCURRENCY_S", "60"))
CLIENTS = 8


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


def test_eight_clients_and_training_get_no_5xx_and_lose_nothing(database: str, tmp_path: Path) -> None:
    url = database
    backend = url.split(":", 1)[0]
    env = deployment_env(url)
    env["MODNN_SCHEDULER_IN_PROCESS"] = "true"  # the embedded default: the worker commits inside serve
    env["MODNN_DECISION_BUDGET_MS"] = "500"
    load, stop = Load(), threading.Event()
    with ServeProcess(env, tmp_path / "serve.log", extra_args=["--no-migrate"], ready_path="/readyz") as api:
        with httpx.Client(base_url=api.base, timeout=60.0) as http:
            house = _create_building(http, "concurrency house", _records(seed=7))
            spare = _create_building(http, "spare house", _records(seed=8)[:96])
            first = http.post(f"/v1/buildings/{house['id']}/training-runs", json={"kinds": ["modnn"]}, headers=ADMIN)
            assert first.status_code == 202, first.text  # commits its versions while the clients run
        threads = [threading.Thread(target=_client_loop, args=(api.base, k, house, spare, load, stop), daemon=True)
                   for k in range(CLIENTS)]
        started = time.monotonic()
        for t in threads:
            t.start()
        time.sleep(DURATION_S)
        stop.set()
        for t in threads:
            t.join(120)
        elapsed = time.monotonic() - started
        log = api.log()
    summary = {f"{op} {status}": n for (op, status), n in sorted(load.statuses.items())}
    print(f"\n{backend}: {sum(load.statuses.values())} requests in {elapsed:.0f} s: {summary}")
    assert not load.server_errors, (load.server_errors[:10], log[-3000:])
    assert "Traceback" not in log, log[-5000:]
    assert load.statuses[("readings", 200)] > 0 and load.statuses[("decision", 200)] > 0, summary

    engine = create_engine(url)
    try:
        with engine.connect() as conn:
            stored = Counter(_utc(ts) for (ts,) in conn.execute(select(Reading.ts).where(Reading.building_id == house["id"])))
            champions = conn.execute(select(ModelVersion.building_id, func.count()).where(
                ModelVersion.status == "champion").group_by(ModelVersion.building_id)).all()
            active = conn.execute(select(TrainingRun.building_id, func.count()).where(
                TrainingRun.status.in_(["queued", "running"])).group_by(TrainingRun.building_id)).all()
            versions = {v for (v,) in conn.execute(select(ModelVersion.version).where(ModelVersion.building_id == house["id"]))}
            made = {v for (r,) in conn.execute(select(TrainingRun.result).where(
                TrainingRun.building_id == house["id"], TrainingRun.status == "succeeded")) for v in (r or {}).get("versions", [])}
            audit = Counter(a for (a,) in conn.execute(select(ModelAuditEntry.action).where(
                ModelAuditEntry.building_id == house["id"])))
    finally:
        engine.dispose()
    accepted = {_utc(datetime.fromisoformat(t)) for t in load.accepted}
    assert max(stored.values()) == 1  # once each
    missing = [t for t in accepted if t not in stored]
    assert not missing, missing[:5]
    assert all(n == 1 for _, n in champions), champions
    assert all(n == 1 for _, n in active), active
    assert made and made <= versions, (made, versions)
    assert audit["promote"] >= load.promoted and audit["rollback"] >= load.rolled_back, (audit, load.promoted)
