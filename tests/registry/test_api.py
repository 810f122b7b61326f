"""The registry over HTTP: training runs, model versions, dashboard views, promote / force / rollback, audit, auth.

Runs are executed in-process here (the child's code path; tests/registry/test_worker_process.py and
test_scheduler_processes.py cover the real processes).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Iterator
from typing import Any

import pytest
from sqlalchemy import Engine

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from fastapi.testclient import TestClient

from service.api.app import create_app
from service.config import Settings
from service.domain import training
from service.domain.training_worker import execute
from service.storage.db import make_sessionmaker
from tests.conftest import ADMIN_TOKEN
from tests.registry.test_execution import LOOSE_GATE

ADMIN = {"Authorization": f"Bearer {ADMIN_TOKEN}"}


def drain(engine: Engine, settings: Settings) -> list[str]:
    """Claim and execute every queued run in this process; return their ids."""
    sm = make_sessionmaker(engine)
    done: list[str] = []
    while True:
        with sm() as s:
            run = training.claim_next(s, owner="api-test", lease_s=60)
        if run is None:
            return done
        execute(sm, run_id=run.id, owner="api-test", settings=settings)
        done.append(run.id)


@pytest.fixture
def settings(tiny_settings: Callable[..., Settings]) -> Settings:
    return tiny_settings(**LOOSE_GATE, first_training_days=10)  # the RC fake has 10 days


@pytest.fixture
def api(settings: Settings, engine: Engine) -> Iterator[TestClient]:
    with TestClient(create_app(settings, engine=engine)) as c:
        yield c


def building(api: TestClient, name: str = "house") -> dict[str, Any]:
    r = api.post("/v1/buildings", json={"name": name, "timezone": "Etc/GMT+7"}, headers=ADMIN)
    assert r.status_code == 201, r.text
    body = r.json()
    body["headers"] = {"Authorization": f"Bearer {body['gateway_token']}"}
    return body


def post_readings(api: TestClient, b: dict[str, Any], records: list[dict[str, Any]]) -> dict[str, Any]:
    r = api.post(f"/v1/buildings/{b['id']}/readings", json={"readings": records}, headers=b["headers"])
    assert r.status_code == 200, r.text
    return r.json()  # type: ignore[no-any-return]


def test_readings_response_reports_the_run_the_data_trigger_queued(api: TestClient, rc_records) -> None:
    b = building(api)
    first = post_readings(api, b, rc_records[:-1])
    assert first["training_run"] is None
    second = post_readings(api, b, rc_records[-1:])
    run = second["training_run"]
    assert run is not None and run["status"] == "queued"
    # The gateway polls it on its own building's path, as the bridge does.
    polled = api.get(f"/v1/buildings/{b['id']}/training-runs/{run['id']}", headers=b["headers"])
    assert polled.status_code == 200
    body = polled.json()
    assert (body["trigger"], body["requested_by"], body["status"], body["kinds"]) == ("data", "scheduler", "queued", ["modnn", "lstm"])
    assert body["data_end"] == "2017-06-11T07:00:00Z" and body["progress"] == {"stage": "queued", "kind": None, "epoch": None,
                                                                               "max_epochs": None, "train_loss": None,
                                                                               "val_loss": None, "updated_at": None}
    # Still active: every later batch reports the same run.
    assert post_readings(api, b, rc_records[:1])["training_run"] == run


def test_manual_run_conflict_validation_and_auth(api: TestClient, rc_records) -> None:
    b = building(api)
    other = building(api, "other")
    url = f"/v1/buildings/{b['id']}/training-runs"
    assert api.post(url, json={}, headers=b["headers"]).status_code == 403
    assert api.post(url, json={}, headers=other["headers"]).status_code == 403
    assert api.post(url, json={}).status_code == 401
    assert api.post(url, json={"kinds": ["gpt"]}, headers=ADMIN).status_code == 422
    assert api.post(url, json={"kinds": []}, headers=ADMIN).status_code == 422
    assert api.post(url, json={"colour": "red"}, headers=ADMIN).status_code == 422
    bad_window = {"data_start": "2017-06-03T00:00:00-07:00", "data_end": "2017-06-02T00:00:00-07:00"}
    assert api.post(url, json=bad_window, headers=ADMIN).status_code == 422
    assert api.post("/v1/buildings/nope/training-runs", json={}, headers=ADMIN).status_code == 404

    created = api.post(url, json={"kinds": ["modnn"]}, headers=ADMIN)
    assert created.status_code == 202, created.text
    run = created.json()
    assert (run["status"], run["trigger"], run["requested_by"], run["kinds"], run["attempt"]) == (
        "queued", "manual", "admin", ["modnn"], 0)
    again = api.post(url, headers=ADMIN)  # no body at all: the defaults
    assert again.status_code == 409
    assert again.json() == {"error": {
        "code": "conflict",
        "message": f"building {b['id']!r} already has a queued training run {run['id']}",
        "details": [{"row": None, "field": "training_run_id", "reason": run["id"]}],
    }}
    assert api.get(f"/v1/training-runs/{run['id']}", headers=ADMIN).json()["id"] == run["id"]
    assert api.get(f"/v1/training-runs/{run['id']}", headers=b["headers"]).status_code == 403
    assert api.get("/v1/training-runs/nope", headers=ADMIN).status_code == 404
    assert api.get(f"/v1/buildings/{other['id']}/training-runs/{run['id']}", headers=ADMIN).status_code == 404
    assert api.get(f"{url}/{run['id']}", headers=other["headers"]).status_code == 403
    assert api.get(url, headers=b["headers"]).status_code == 403
    listed = api.get(url, headers=ADMIN).json()["training_runs"]
    assert [r["id"] for r in listed] == [run["id"]]


def test_registry_flow_promote_force_rollback_and_the_audit_log(
    api: TestClient, engine: Engine, settings: Settings, rc_records
) -> None:
    b = building(api)
    base = f"/v1/buildings/{b['id']}"
    post_readings(api, b, rc_records)
    [run_id] = drain(engine, settings)
    run = api.get(f"{base}/training-runs/{run_id}", headers=ADMIN).json()
    assert run["status"] == "succeeded" and run["error"] is None and run["duration_s"] > 0
    assert run["versions"] == [{"version": 1, "kind": "modnn", "status": "champion"},
                               {"version": 2, "kind": "lstm", "status": "rejected"}]
    assert run["result"]["promoted_version"] == 1 and run["progress"]["stage"] == "done"

    listed = api.get(f"{base}/models", headers=ADMIN).json()
    assert listed["champion_version"] == 1
    assert [(m["version"], m["status"], m["has_policy"]) for m in listed["models"]] == [(2, "rejected", False), (1, "champion", True)]
    assert "artifact" not in listed["models"][0] and "history" not in listed["models"][0]
    detail = api.get(f"{base}/models/1", headers=ADMIN).json()
    assert detail["kind"] == "modnn" and len(detail["history"]) == 2 and len(detail["data_digest"]) == 64
    assert detail["policy_metrics"] is not None and detail["gate"]["passed"] is True
    assert api.get(f"{base}/models/99", headers=ADMIN).status_code == 404
    assert api.get(f"{base}/models", headers=b["headers"]).status_code == 403

    # Dashboard views, rebuilt from the artifact and the stored readings.
    jac = api.get(f"{base}/models/1/jacobian", headers=ADMIN).json()
    assert len(jac["matrix"]) == 96 and all(len(r) == 96 for r in jac["matrix"])
    assert jac["min_causal"] > 0 and jac["max_abs_noncausal"] == 0 and jac["data_digest_matches"] is True
    assert jac["window"] == jac["n_windows"] - 1
    first = api.get(f"{base}/models/1/jacobian?window=0", headers=ADMIN).json()
    assert first["window"] == 0 and first["decision_timestamp"] < jac["decision_timestamp"]
    out_of_range = api.get(f"{base}/models/1/jacobian?window={jac['n_windows']}", headers=ADMIN)
    assert out_of_range.status_code == 422 and out_of_range.json()["error"]["details"][0]["field"] == "window"
    cons = api.get(f"{base}/models/2/consistency?window=3", headers=ADMIN).json()
    assert cons["window"] == 3 and len(cons["trajectories"]["max_cooling_c"]) == 96
    assert cons["mmd"]["model_pairs"] and cons["mmd"]["data_pairs"]
    preds = api.get(f"{base}/models/1/predictions", headers=ADMIN).json()
    assert len(preds["windows"]) == 4 and all(len(w["predicted_c"]) == 96 for w in preds["windows"])
    assert len(api.get(f"{base}/models/1/predictions?window=2", headers=ADMIN).json()["windows"]) == 1

    # Promotion: a rejected version without a control law is refused, with the reasons, unless forced.
    refused = api.post(f"{base}/models/2/promote", json={"reason": "try it"}, headers=ADMIN)
    assert refused.status_code == 409
    err = refused.json()["error"]
    assert err["code"] == "conflict" and "failed the gate" in err["message"]
    assert [d["field"] for d in err["details"]] == ["trv_plus_ch", "trv_minus_ch", "jacobian_min", "trv_probe_ch",
                                                    "policy_artifact"]
    no_reason = api.post(f"{base}/models/2/promote", json={"force": True, "reason": "  "}, headers=ADMIN)
    assert no_reason.status_code == 422 and no_reason.json()["error"]["details"][0]["field"] == "reason"
    for headers in (b["headers"],):
        assert api.post(f"{base}/models/2/promote", json={"force": True, "reason": "x"}, headers=headers).status_code == 403
        assert api.post(f"{base}/rollback", json={"reason": "x"}, headers=headers).status_code == 403
    forced = api.post(f"{base}/models/2/promote", json={"force": True, "reason": "operator test"}, headers=ADMIN)
    assert forced.status_code == 200 and forced.json()["status"] == "champion"
    assert api.post(f"{base}/models/2/promote", json={}, headers=ADMIN).status_code == 409  # already champion
    promoted = api.post(f"{base}/models/1/promote", json={"reason": "back to physics"}, headers=ADMIN)
    assert promoted.status_code == 200 and promoted.json()["version"] == 1
    rolled = api.post(f"{base}/rollback", json={"reason": "undo"}, headers=ADMIN)
    assert rolled.status_code == 200 and rolled.json()["version"] == 2
    statuses = {m["version"]: m["status"] for m in api.get(f"{base}/models", headers=ADMIN).json()["models"]}
    assert statuses == {1: "retired", 2: "champion"}
    log = api.get(f"{base}/audit", headers=ADMIN).json()["entries"]
    assert [(e["action"], e["from_version"], e["to_version"], e["actor"], e["reason"]) for e in log] == [
        ("reject", None, 2, "scheduler", "failed the gate: trv_plus_ch, trv_minus_ch, jacobian_min, trv_probe_ch"),
        ("auto_promote", None, 1, "scheduler", log[1]["reason"]),
        ("force_promote", 1, 2, "admin", "operator test"),
        ("promote", 2, 1, "admin", "back to physics"),
        ("rollback", 1, 2, "admin", "undo"),
    ]
    assert [e["id"] for e in log] == sorted(e["id"] for e in log)
    assert api.get(f"{base}/audit", headers=b["headers"]).status_code == 403
    # v2's predecessor was v1: one more rollback goes there, then there is nothing before v1.
    assert api.post(f"{base}/rollback", json={}, headers=ADMIN).json()["version"] == 1
    nothing = api.post(f"{base}/rollback", json={}, headers=ADMIN)
    assert nothing.status_code == 409 and "no previous champion" in nothing.json()["error"]["message"]


def test_rollback_without_a_champion_is_a_conflict(api: TestClient) -> None:
    b = building(api)
    r = api.post(f"/v1/buildings/{b['id']}/rollback", json={"reason": "x"}, headers=ADMIN)
    assert r.status_code == 409 and "no champion" in r.json()["error"]["message"]
    assert api.post(f"/v1/buildings/{b['id']}/models/1/promote", json={}, headers=ADMIN).status_code == 404
