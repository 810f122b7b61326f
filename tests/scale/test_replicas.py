"""Two API replicas and two training workers on one Postgres database.

One deployment for the module: two ``modnn serve`` processes (API 1 and API 2, no scheduler
inside) and two ``modnn scheduler`` processes (the workers), all real processes on one fresh,
migrated Postgres database, with tiny training (tests/registry/conftest.py's TINY_TRAINING), an
open gate, a 2 s lease (renewed every 0.67 s) and a 0.1 s worker poll. The data trigger and the
cron schedule are off (first training after 3650 days, ``MODNN_RETRAIN_CRON=off``): every run is
queued through the admin API, so the test knows what runs when. A poller thread reads the
``training_runs`` table every 0.1 s throughout.

- (b) a worker SIGKILLed while it trains a run: the other worker re-queues the run when the lease
  has expired and finishes it (attempt 2); the killed worker's orphaned training child gives up;
- (a) a rollback and a promotion made through API 1 are served by API 2 at its very next decision
  request (the decision's ``model_version`` changes; the champion is looked up per decision and
  the artifact is cached by version, so both versions are already loaded);
- (c) no building ever has two queued/running runs: never seen by the poller, no two runs of a
  building overlap in time, a second run through the other replica answers 409, and the partial
  unique index refuses a second active row written straight to the database.
"""

from __future__ import annotations

import json
import os
import signal
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import pytest
from sqlalchemy import Connection, create_engine, text
from sqlalchemy.exc import IntegrityError

from tests.conftest import ADMIN_TOKEN
from tests.db_sampler import DbSampler
from tests.procs import ServeProcess, service_env, start_scheduler, stop_process
from tests.registry.conftest import TINY_TRAINING
from tests.registry.test_execution import LOOSE_GATE

pytestmark = pytest.mark.postgres

ADMIN = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
LEASE_S = 2.0
RUN_TIMEOUT_S = 120.0


def deployment_env(db_url: str) -> dict[str, str]:
    """The MODNN_* settings of every process of the deployment."""
    values: dict[str, Any] = {
        **TINY_TRAINING, **LOOSE_GATE,
        "training_kinds": "modnn",
        "first_training_days": 3650,  # no data-triggered runs: the test queues every run itself
        "retrain_cron": "off",
        "worker_poll_s": 0.1,
        "trigger_poll_s": 5.0,
        "lease_s": LEASE_S,
        "scheduler_in_process": "false",
        "decision_budget_ms": 5000,  # a loaded CI machine; this test is about which version, not latency
        "rate_limit_per_s": 0,
    }
    extra = {f"MODNN_{k.upper()}": json.dumps(v) if isinstance(v, dict) else str(v) for k, v in values.items()}
    return service_env(db_url, ADMIN_TOKEN, **extra)


class RunPoller(DbSampler):
    """Reads training_runs every 0.1 s; remembers the most active runs any building had at once."""

    def __init__(self, db_url: str) -> None:
        super().__init__(db_url, every_s=0.1)
        self.max_active = 0
        self.violations: list[tuple[str, int]] = []
        self.seen_running: dict[str, set[str]] = {}  # run id -> lease owners seen while running

    def sample(self, conn: Connection) -> None:
        rows = conn.execute(text(
            "SELECT id, building_id, status, lease_owner FROM training_runs "
            "WHERE status IN ('queued', 'running')"
        )).all()
        per_building: dict[str, int] = {}
        for run_id, building_id, status, owner in rows:
            per_building[building_id] = per_building.get(building_id, 0) + 1
            if status == "running" and owner:
                self.seen_running.setdefault(run_id, set()).add(owner)
        for building_id, n in per_building.items():
            self.max_active = max(self.max_active, n)
            if n > 1:
                self.violations.append((building_id, n))


@dataclass
class Deployment:
    db_url: str
    apis: list[ServeProcess]
    workers: list[Any]  # subprocess.Popen of `modnn scheduler`
    worker_logs: list[Path]
    poller: RunPoller
    buildings: dict[str, dict[str, Any]] = field(default_factory=dict)  # name -> {id, token, at}
    notes: dict[str, Any] = field(default_factory=dict)

    def http(self, i: int) -> httpx.Client:
        return httpx.Client(base_url=self.apis[i].base, timeout=30.0)

    def logs(self) -> str:
        parts = [f"--- {a.log_path.name}\n{a.log()[-3000:]}" for a in self.apis]
        parts += [f"--- {p.name}\n{p.read_text(errors='replace')[-3000:]}" for p in self.worker_logs]
        return "\n".join(parts)


def _processes_mentioning(needle: str) -> list[int]:
    """Return the pids whose command line contains ``needle`` (Linux /proc)."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if needle.encode() in (entry / "cmdline").read_bytes():
                    found.append(int(entry.name))
            except OSError:
                pass
    return found


def _records(seed: int) -> list[dict[str, Any]]:
    from tests.ml.rc_fake import simulate

    return simulate(days=10, seed=seed).records()


def _create_building(http: httpx.Client, name: str, records: list[dict[str, Any]]) -> dict[str, Any]:
    r = http.post("/v1/buildings", json={"name": name, "timezone": "Etc/GMT+7"}, headers=ADMIN)
    assert r.status_code == 201, r.text
    b = r.json()
    gw = {"Authorization": f"Bearer {b['gateway_token']}"}
    posted = http.post(f"/v1/buildings/{b['id']}/readings", json={"readings": records}, headers=gw)
    assert posted.status_code == 200, posted.text
    assert posted.json()["training_run"] is None  # the data trigger is off
    return {"id": b["id"], "headers": gw, "at": records[-1]["timestamp"]}


def _queue(http: httpx.Client, building_id: str) -> str:
    r = http.post(f"/v1/buildings/{building_id}/training-runs", json={"kinds": ["modnn"]}, headers=ADMIN)
    assert r.status_code == 202, r.text
    return str(r.json()["id"])


def _run(http: httpx.Client, run_id: str) -> dict[str, Any]:
    r = http.get(f"/v1/training-runs/{run_id}", headers=ADMIN)
    assert r.status_code == 200, r.text
    return dict(r.json())


def _wait_run(dep: Deployment, run_id: str, until: Any, what: str) -> dict[str, Any]:
    deadline = time.monotonic() + RUN_TIMEOUT_S
    with dep.http(0) as http:
        while time.monotonic() < deadline:
            run = _run(http, run_id)
            if until(run):
                return run
            if run["status"] == "failed":
                raise AssertionError(f"run {run_id} failed: {run['error']}\n{dep.logs()}")
            time.sleep(0.1)
    raise AssertionError(f"run {run_id} never {what}: {run}\n{dep.logs()}")


def _decision(http: httpx.Client, b: dict[str, Any]) -> dict[str, Any]:
    r = http.get(f"/v1/buildings/{b['id']}/decision", params={"at": b["at"]}, headers=b["headers"])
    assert r.status_code == 200, r.text
    return dict(r.json())


def _serve_version(http: httpx.Client, b: dict[str, Any], version: int) -> dict[str, Any]:
    """Ask for decisions until one is the policy of ``version`` (the first loads it in the background)."""
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        d = _decision(http, b)
        if d["source"] == "policy" and d["model_version"] == version:
            return d
        assert d["reason"].startswith("model_loading") or d["model_version"] != version, d
        time.sleep(0.2)
    raise AssertionError(f"v{version} never served: {d}")


@pytest.fixture(scope="module")
def deployment(pg_url: str, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Deployment]:
    tmp = tmp_path_factory.mktemp("scale")
    env = deployment_env(pg_url)
    apis = [ServeProcess(env, tmp / f"api-{i}.log", extra_args=["--no-migrate"], ready_path="/readyz")
            for i in range(2)]
    worker_logs = [tmp / f"worker-{i}.log" for i in range(2)]
    poller = RunPoller(pg_url)
    workers: list[Any] = []
    try:
        for api in apis:
            api.spawn()
        workers = [start_scheduler(env, log) for log in worker_logs]
        for api in apis:
            api.wait()
        poller.start()
        yield Deployment(pg_url, apis, workers, worker_logs, poller)
    finally:
        poller.stop()
        for w in workers:
            stop_process(w, timeout_s=20)
        for api in apis:
            api.stop()


def test_a_killed_worker_s_run_is_finished_by_the_other(deployment: Deployment) -> None:
    dep = deployment
    with dep.http(0) as api1, dep.http(1) as api2:
        dep.buildings["a"] = _create_building(api1, "house a", _records(seed=3))
        dep.buildings["b"] = _create_building(api2, "house b", _records(seed=4))
        run_a = _queue(api1, dep.buildings["a"]["id"])
        run_b = _queue(api2, dep.buildings["b"]["id"])
        # One run per building across replicas: a second one for A through the other API is refused.
        again = api2.post(f"/v1/buildings/{dep.buildings['a']['id']}/training-runs", json={}, headers=ADMIN)
        assert again.status_code == 409, again.text
        assert again.json()["error"]["details"][0]["reason"] == run_a
    # Kill A's worker once its training child is at work (it wrote a stage past "starting": loading,
    # training, ...): SIGKILL, no clean-up at all.
    _wait_run(dep, run_a, lambda r: r["status"] == "running"
              and (r["progress"] or {}).get("stage") not in (None, "starting"), "started its child")
    engine = create_engine(dep.db_url)
    try:
        with engine.connect() as conn:
            owner = conn.execute(text("SELECT lease_owner FROM training_runs WHERE id = :id"), {"id": run_a}).scalar_one()
    finally:
        engine.dispose()
    victim_pid = int(owner.split(":")[1])  # host:pid:random (service.domain.worker.new_owner_id)
    victim = next(i for i, w in enumerate(dep.workers) if w.pid == victim_pid)
    killed_at = time.monotonic()
    os.kill(victim_pid, signal.SIGKILL)
    dep.workers[victim].wait(10)
    dep.notes["victim"] = victim
    survivor = 1 - victim

    done_a = _wait_run(dep, run_a, lambda r: r["status"] == "succeeded", "succeeded")
    done_b = _wait_run(dep, run_b, lambda r: r["status"] == "succeeded", "succeeded")
    took = time.monotonic() - killed_at
    assert done_a["attempt"] == 2, done_a
    assert done_a["result"]["promoted_version"] == 1, done_a
    assert done_b["status"] == "succeeded" and done_b["result"]["promoted_version"] == 1, done_b
    owners = dep.poller.seen_running[run_a]
    assert len(owners) == 2 and any(o.split(":")[1] == str(dep.workers[survivor].pid) for o in owners), owners
    survivor_log = dep.worker_logs[survivor].read_text()
    assert f"executing run {run_a}" in survivor_log, dep.logs()
    assert "re-queued" in survivor_log or "expired" in survivor_log, dep.logs()
    assert took < RUN_TIMEOUT_S
    # The killed worker's training child noticed its parent was gone and exited (no orphan keeps training).
    deadline = time.monotonic() + 30
    while _processes_mentioning(owner) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert _processes_mentioning(owner) == []


def test_a_promotion_through_api_1_is_served_by_api_2_at_its_next_decision(deployment: Deployment) -> None:
    dep = deployment
    a = dep.buildings["a"]
    with dep.http(0) as api1, dep.http(1) as api2:
        # Both replicas serve v1, then a second run makes v2 the champion; both serve v2.
        _serve_version(api1, a, 1)
        _serve_version(api2, a, 1)
        run2 = _queue(api2, a["id"])
        done = _wait_run(dep, run2, lambda r: r["status"] == "succeeded", "succeeded")
        assert done["result"]["promoted_version"] == 2, done
        _serve_version(api1, a, 2)
        _serve_version(api2, a, 2)

        # (a) Rollback through API 1: API 2's very next decision is v1's.
        r = api1.post(f"/v1/buildings/{a['id']}/rollback", json={"reason": "scale test"}, headers=ADMIN)
        assert r.status_code == 200 and r.json()["version"] == 1, r.text
        t0 = time.perf_counter()
        d = _decision(api2, a)
        assert (d["source"], d["model_version"]) == ("policy", 1), d
        lag_ms = (time.perf_counter() - t0) * 1000
        # A forced promotion back to v2 through API 1: the same.
        r = api1.post(f"/v1/buildings/{a['id']}/models/2/promote", json={"reason": "scale test", "force": True},
                      headers=ADMIN)
        assert r.status_code == 200 and r.json()["status"] == "champion", r.text
        d = _decision(api2, a)
        assert (d["source"], d["model_version"]) == ("policy", 2), d
        assert _decision(api1, a)["model_version"] == 2
        audit = api2.get(f"/v1/buildings/{a['id']}/audit", headers=ADMIN).json()
        actions = [e["action"] for e in audit["entries"]]
        assert actions[-2:] == ["rollback", "promote"] or actions[-2:] == ["rollback", "force_promote"], actions
    assert lag_ms < 15 * 60 * 1000  # served within one decision interval (in fact at the next request)


def test_no_building_ever_has_two_runs_at_once(deployment: Deployment) -> None:
    dep = deployment
    assert dep.poller.samples > 50, dep.poller.samples
    assert dep.poller.violations == [] and dep.poller.max_active == 1, dep.poller.violations
    engine = create_engine(dep.db_url)
    try:
        with engine.connect() as conn:
            runs = conn.execute(text(
                "SELECT building_id, started_at, finished_at, status FROM training_runs ORDER BY started_at"
            )).all()
            assert len(runs) == 3 and {r.status for r in runs} == {"succeeded"}, runs
            by_building: dict[str, list[Any]] = {}
            for r in runs:
                by_building.setdefault(r.building_id, []).append(r)
            for rs in by_building.values():
                for earlier, later in zip(rs, rs[1:], strict=False):
                    assert earlier.finished_at <= later.started_at, (earlier, later)
            index = conn.execute(text(
                "SELECT indexdef FROM pg_indexes WHERE indexname = 'uq_training_runs_active_building'"
            )).scalar_one()
            assert "UNIQUE" in index and "queued" in index and "running" in index, index
        # Workers stopped, so a queued row stays queued; a second active row is refused by the index.
        for w in dep.workers:
            stop_process(w, timeout_s=20)
        building_id = dep.buildings["b"]["id"]
        insert = text(
            "INSERT INTO training_runs (id, building_id, status, trigger, kinds, requested_by, created_at, attempt) "
            "VALUES (:id, :b, :status, 'manual', '[\"modnn\"]', 'test', now(), 0)"
        )
        with engine.begin() as conn:
            conn.execute(insert, {"id": str(uuid.uuid4()), "b": building_id, "status": "queued"})
        for status in ("queued", "running"):
            with pytest.raises(IntegrityError, match="uq_training_runs_active_building"), engine.begin() as conn:
                conn.execute(insert, {"id": str(uuid.uuid4()), "b": building_id, "status": status})
    finally:
        engine.dispose()
