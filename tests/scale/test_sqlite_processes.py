"""Two ``modnn serve`` processes on one SQLite file, each with its in-process scheduler (the SQLite default).

What SQLite supports beyond the one embedded process (docs/capacity.md): several processes on
ONE host sharing the file (WAL; writers take ``BEGIN IMMEDIATE`` and queue on the 10 s busy
timeout). Two processes started like this each run a training worker; a run queued through one
is executed once (the conditional ``UPDATE ... WHERE status = 'queued'`` claim), a promotion or
rollback through one is served by the other at its next decision, and decisions keep answering
200 on both while a run writes its progress and result. Never across hosts: SQLite's locking
does not hold on network file systems (use Postgres).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import httpx

from service.storage import migrate
from tests.conftest import ADMIN_TOKEN
from tests.procs import ServeProcess
from tests.scale.test_replicas import (
    ADMIN,
    RUN_TIMEOUT_S,
    _create_building,
    _decision,
    _queue,
    _records,
    _run,
    _serve_version,
    deployment_env,
)


def _wait_succeeded(http: httpx.Client, run_id: str, apis: list[ServeProcess],
                    during: Any = None) -> dict[str, Any]:
    deadline = time.monotonic() + RUN_TIMEOUT_S
    while time.monotonic() < deadline:
        run = _run(http, run_id)
        if run["status"] in ("succeeded", "failed"):
            assert run["status"] == "succeeded", (run["error"], [a.log()[-3000:] for a in apis])
            return run
        if during is not None:
            during()
        time.sleep(0.1)
    raise AssertionError(f"run {run_id} did not finish: {[a.log()[-3000:] for a in apis]}")


def test_two_serve_processes_share_one_sqlite_file(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'shared.db'}"
    migrate.upgrade(url)
    env = deployment_env(url)
    del env["MODNN_SCHEDULER_IN_PROCESS"]  # the SQLite default: a scheduler and worker in each serve
    assert ADMIN["Authorization"].endswith(ADMIN_TOKEN)
    apis = [ServeProcess(env, tmp_path / f"api-{i}.log", log_level="info", extra_args=["--no-migrate"],
                         ready_path="/readyz") for i in range(2)]
    for api in apis:
        api.spawn()
    try:
        for api in apis:
            api.wait()
        with httpx.Client(base_url=apis[0].base, timeout=30) as api1, \
                httpx.Client(base_url=apis[1].base, timeout=30) as api2:
            b = _create_building(api2, "sqlite house", _records(seed=5))  # written by process 2
            statuses: list[int] = []

            def decide_on_both() -> None:
                for http in (api1, api2):
                    r = http.get(f"/v1/buildings/{b['id']}/decision", params={"at": b["at"]}, headers=b["headers"])
                    statuses.append(r.status_code)

            run1 = _wait_succeeded(api1, _queue(api1, b["id"]), apis, during=decide_on_both)
            assert (run1["attempt"], run1["result"]["promoted_version"]) == (1, 1), run1
            _serve_version(api1, b, 1)
            _serve_version(api2, b, 1)
            run2 = _wait_succeeded(api2, _queue(api2, b["id"]), apis, during=decide_on_both)
            assert (run2["attempt"], run2["result"]["promoted_version"]) == (1, 2), run2
            _serve_version(api1, b, 2)
            _serve_version(api2, b, 2)
            assert statuses and set(statuses) == {200}, statuses  # no 503 while the runs wrote

            r = api2.post(f"/v1/buildings/{b['id']}/rollback", json={"reason": "sqlite test"}, headers=ADMIN)
            assert r.status_code == 200 and r.json()["version"] == 1, r.text
            d = _decision(api1, b)
            assert (d["source"], d["model_version"]) == ("policy", 1), d
    finally:
        codes = [api.stop() for api in apis]
    logs = [api.log() for api in apis]
    for run in (run1, run2):
        executing = [line for log in logs for line in log.splitlines() if f"executing run {run['id']}" in line]
        assert len(executing) == 1, executing  # one of the two in-process workers, once
    assert all(c in (0, -15) for c in codes), codes
    assert not any("Traceback" in log for log in logs), logs
