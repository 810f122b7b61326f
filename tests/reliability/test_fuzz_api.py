"""Property-based fuzzing of the whole OpenAPI schema (schemathesis), with and without tokens.

Three runs, all on SQLite (the handlers are the same on Postgres, and the backends have their own tests):

1. Per operation, over the ASGI app: generated requests (schema-valid and schema-violating bodies,
   queries and paths, derandomized so a CI run is repeatable), each sent as four callers (no token, a
   wrong token, a building's gateway token, the admin token), once with the generated building id and
   once with a real building's (and a real model version where the path has one), so the requests get
   past the 404/403 into the handlers.
2. Stateful, over the ASGI app, as the admin and as a gateway: schemathesis follows the OpenAPI links
   (POST /v1/buildings -> the building's operations, training runs -> their versions, GET .../models ->
   each version's operations; service/api/openapi.py) from one call to the next; every operation must
   be reached through them.
3. ``schemathesis run`` (the CLI) with 4 workers against a real ``modnn serve``, as the admin and as a
   gateway (every operation: the admin's answer the gateway 403): examples, fuzzing and stateful
   phases; no failure, and no warning that the schema mis-states what validation accepts.

Every response, in every run: no 5xx, a status the schema documents, the declared content type, and a
body that matches the documented schema. The real building has the RC fake's ten days of readings and
a tiny trained ModNN (trained once per session, a few seconds) as v1 champion with v2 a candidate copy,
so the model views, promotion, rollback and the policy's decisions run for real.

The rules between two parameters (start before end, a longest span) are not JSON Schema; the hooks of
tests/reliability/fuzz_hooks.py keep generated pairs consistent. Bounded for CI (knobs:
``MODNN_FUZZ_EXAMPLES`` per operation, ``MODNN_FUZZ_STATEFUL_EXAMPLES`` scenarios of at most
``MODNN_FUZZ_STATEFUL_STEPS`` calls, ``MODNN_FUZZ_CLI_EXAMPLES`` per operation and phase of the CLI run).
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import subprocess
import sys
import uuid
from collections.abc import Iterator
from datetime import datetime
from pathlib import Path
from typing import Any

import pytest
import schemathesis
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from schemathesis.checks import (
    content_type_conformance,
    not_a_server_error,
    response_schema_conformance,
    status_code_conformance,
)
from schemathesis.generation import GenerationMode
from sqlalchemy import Engine, select
from sqlalchemy.orm import Session

import tests.reliability.fuzz_hooks  # noqa: F401  (registers the hooks: start/end consistent)
from service.api.app import create_app
from service.config import Settings
from service.domain import buildings, readings, training
from service.domain.training_worker import execute
from service.storage import migrate
from service.storage.db import make_engine, make_sessionmaker
from service.storage.models import ModelVersion, TrainingRun
from tests.conftest import ADMIN_TOKEN
from tests.procs import REPO, ServeProcess, service_env
from tests.registry.conftest import TINY_TRAINING, as_readings
from tests.registry.test_execution import LOOSE_GATE

EXAMPLES = int(os.environ.get("MODNN_FUZZ_EXAMPLES", "6"))
STATEFUL_EXAMPLES = int(os.environ.get("MODNN_FUZZ_STATEFUL_EXAMPLES", "50"))
STATEFUL_STEPS = int(os.environ.get("MODNN_FUZZ_STATEFUL_STEPS", "8"))
CLI_EXAMPLES = int(os.environ.get("MODNN_FUZZ_CLI_EXAMPLES", "8"))
CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_schema_conformance]
ADMIN = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
TIMEZONE = "Etc/GMT+7"  # the RC fake's
MAX_BATCH_ROWS = 200  # small batches: a body over maxItems costs little to generate and send
APP_SETTINGS = {"rate_limit_per_s": 0, "max_batch_rows": MAX_BATCH_ROWS}


# --- the real building: readings, a trained model, a finished training run --------------------------


@dataclasses.dataclass(frozen=True)
class Trained:
    """One finished tiny training run on the RC fake: its row and its version's, artifacts included."""

    run: dict[str, Any]
    version: dict[str, Any]


def _row(obj: Any, *, without: tuple[str, ...] = ()) -> dict[str, Any]:
    return {c.key: getattr(obj, c.key) for c in obj.__table__.columns if c.key not in ("id", *without)}


@pytest.fixture(scope="session")
def trained(tmp_path_factory: pytest.TempPathFactory, rc_records: list[dict[str, Any]]) -> Trained:
    """Train ModNN (tiny settings, loose gate, with its control law) once per session on its own database."""
    url = f"sqlite:///{tmp_path_factory.mktemp('trained') / 'trained.db'}"
    migrate.upgrade(url)
    engine = make_engine(url)
    values = {**TINY_TRAINING, **LOOSE_GATE, "first_training_days": 10}
    run_settings = Settings(_env_file=None, database_url=url, admin_token=ADMIN_TOKEN, scheduler_in_process=False,  # type: ignore[call-arg]
                            env="development", **values)
    sm = make_sessionmaker(engine)
    try:
        with sm() as s:
            building, _ = buildings.create(s, name="trained", timezone=TIMEZONE)
            store_readings(s, building.id, rc_records)
            run = training.create(s, building_id=building.id, trigger="manual", requested_by="admin", kinds=["modnn"])
            assert training.claim_next(s, owner="fuzz", lease_s=120) is not None
        assert execute(sm, run_id=run.id, owner="fuzz", settings=run_settings) == "succeeded"
        with sm() as s:
            done = s.get(TrainingRun, run.id)
            mv = s.scalars(select(ModelVersion).where(ModelVersion.building_id == building.id)).one()
            mv.artifact, mv.policy_artifact  # noqa: B018  (load the deferred columns)
            assert mv.status == "champion" and mv.policy_artifact, (mv.status, mv.status_reason)
            return Trained(run=_row(done, without=("building_id",)), version=_row(mv, without=("building_id", "training_run_id")))
    finally:
        engine.dispose()


def store_readings(session: Session, building_id: str, records: list[dict[str, Any]]) -> None:
    """Store the records through the domain (its clock far after them: nothing is "in the future")."""
    readings.ingest(session, building_id=building_id, readings=as_readings(records),
                    now=datetime.fromisoformat("2030-01-01T00:00:00+00:00"))


def seed(engine: Engine, trained: Trained, records: list[dict[str, Any]]) -> dict[str, Any]:
    """A building with the readings, the finished run, its version as v1 champion and a copy as v2 candidate."""
    with make_sessionmaker(engine)() as s:
        building, token = buildings.create(s, name="fuzz", timezone=TIMEZONE)
        store_readings(s, building.id, records)
        run_id = str(uuid.uuid4())
        s.add(TrainingRun(id=run_id, building_id=building.id, **trained.run))
        s.flush()  # the run before the versions that name it
        s.add(ModelVersion(building_id=building.id, training_run_id=run_id, **trained.version))
        s.add(ModelVersion(building_id=building.id, training_run_id=run_id,
                           **{**trained.version, "version": 2, "status": "candidate", "promoted_at": None,
                              "status_reason": "a copy of v1, for promotion and rollback"}))
        s.commit()
        return {"building_id": building.id, "run_id": run_id, "gateway": {"Authorization": f"Bearer {token}"}}


@pytest.fixture
def fuzz_target(settings_factory: Any, engine: Engine, trained: Trained, rc_records: list[dict[str, Any]]) -> dict[str, Any]:
    """The app (its own engine, no rate limit, small batches) and the seeded building."""
    app = create_app(settings_factory(**APP_SETTINGS), engine=engine)
    return {"app": app, **seed(engine, trained, rc_records)}


# --- 1. every operation on its own -------------------------------------------------------------------


def _operations() -> list[tuple[str, str]]:
    """(METHOD, path) of every operation, read from the schema of an app that is never served."""
    app = create_app(Settings(_env_file=None, database_url="sqlite://", scheduler_in_process=False))  # type: ignore[call-arg]
    loaded = schemathesis.openapi.from_asgi("/openapi.json", app)
    return [(op.method.upper(), op.path) for op in (r.ok() for r in loaded.get_all_operations())]


OPERATIONS = _operations()
CALLERS = {
    "no token": None,
    "wrong token": {"Authorization": "Bearer mgw_not-a-real-token"},
    "admin": ADMIN,
}


def _with_auth(case: Any, headers: dict[str, str] | None) -> None:
    case.headers = {k: v for k, v in (case.headers or {}).items() if k.lower() != "authorization"}
    if headers:
        case.headers.update(headers)


def check_case(case: Any, target: dict[str, Any]) -> None:
    """Send the case as every caller, with the generated and with the real ids; validate each answer."""
    callers = {**CALLERS, "gateway": target["gateway"]}
    generated = dict(case.path_parameters or {})
    variants = [generated]
    if "building_id" in generated:
        real = {**generated, "building_id": target["building_id"]}
        real.update({k: v for k, v in (("version", 1), ("run_id", target["run_id"])) if k in generated})
        variants.append(real)
    for path_parameters in variants:
        case.path_parameters = path_parameters
        for headers in callers.values():
            _with_auth(case, headers)
            case.call_and_validate(checks=CHECKS)


@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)
@pytest.mark.parametrize(("method", "path"), OPERATIONS, ids=[f"{m} {p}" for m, p in OPERATIONS])
def test_no_5xx_and_every_response_matches_its_schema(method: str, path: str, fuzz_target: dict[str, Any]) -> None:
    live = schemathesis.openapi.from_asgi("/openapi.json", fuzz_target["app"])
    operation = live[path][method]

    # Schema-valid requests and schema-violating ones (wrong types, missing fields, bad formats).
    cases = st.one_of(operation.as_strategy(GenerationMode.POSITIVE), operation.as_strategy(GenerationMode.NEGATIVE))

    @given(case=cases)
    @settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True,
              database=None)
    def fuzz(case: Any) -> None:
        check_case(case, fuzz_target)

    fuzz()


# --- 2. stateful: from one call to the next through the links ------------------------------------------


def _resolve(document: dict[str, Any], schema: dict[str, Any]) -> dict[str, Any]:
    while "$ref" in schema:
        schema = document["components"]["schemas"][schema["$ref"].rsplit("/", 1)[-1]]
    branches = [b for b in schema.get("anyOf", []) if b.get("type") != "null"]
    return _resolve(document, branches[0]) if len(branches) == 1 else schema


def _pointer_exists(document: dict[str, Any], schema: dict[str, Any], pointer: str) -> bool:
    """Tell whether a JSON pointer into a response body names a field of the body's schema."""
    for part in pointer.strip("/").split("/"):
        schema = _resolve(document, schema)
        if part.isdigit():
            if "items" not in schema:
                return False
            schema = schema["items"]
        elif part in schema.get("properties", {}):
            schema = schema["properties"][part]
        else:
            return False
    return True


def test_the_links_reach_every_operation_and_name_real_fields() -> None:
    """Statically: from the operations without path parameters, the links lead to every other operation,
    and each link's expression names a field of its source's response (or a path parameter of its request)."""
    app = create_app(Settings(_env_file=None, database_url="sqlite://", scheduler_in_process=False))  # type: ignore[call-arg]
    document = app.openapi()
    by_id = {op["operationId"]: (m.upper(), p) for p, item in document["paths"].items() for m, op in item.items()}
    edges: dict[tuple[str, str], set[tuple[str, str]]] = {}
    for path, item in document["paths"].items():
        for method, operation in item.items():
            for response in operation["responses"].values():
                for link in response.get("links", {}).values():
                    target = by_id[link["operationId"]]
                    edges.setdefault((method.upper(), path), set()).add(target)
                    assert set(link["parameters"]) == {f"path.{n}" for n in re.findall(r"\{([^}]+)\}", target[1])}
                    for expression in link["parameters"].values():
                        if expression.startswith("$request.path."):
                            assert "{" + expression.removeprefix("$request.path.") + "}" in path, (path, expression)
                            continue
                        body = response["content"]["application/json"]["schema"]
                        pointer = expression.removeprefix("$response.body#")
                        assert _pointer_exists(document, body, pointer), (method, path, expression)
    reached = {(m, p) for m, p in OPERATIONS if "{" not in p}
    frontier = list(reached)
    while frontier:
        for target in edges.get(frontier.pop(), set()) - reached:
            reached.add(target)
            frontier.append(target)
    assert set(OPERATIONS) - reached == set()


# What each caller may reach with identifiers a link supplied: the gateway gets no version or run id
# (the model list and the run list are the admin's), and an admin-only operation answers it 403.
GATEWAY_OPERATIONS = {
    ("GET", "/v1/buildings/{building_id}"),
    ("GET", "/v1/buildings/{building_id}/readings"),
    ("POST", "/v1/buildings/{building_id}/readings"),
    ("GET", "/v1/buildings/{building_id}/forecasts"),
    ("POST", "/v1/buildings/{building_id}/forecasts"),
    ("GET", "/v1/buildings/{building_id}/decision"),
    ("GET", "/v1/buildings/{building_id}/decisions"),
}


@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)
@pytest.mark.parametrize("caller", ["admin", "gateway"])
def test_stateful_runs_follow_the_links(caller: str, fuzz_target: dict[str, Any]) -> None:
    headers = ADMIN if caller == "admin" else fuzz_target["gateway"]
    schema = schemathesis.openapi.from_asgi("/openapi.json", fuzz_target["app"])
    # The document's links only: schemathesis would add links it infers (POST /v1/buildings -> the model
    # views, with a building id and a made-up version), which crowd out the declared ones.
    schema.config.phases.stateful.inference.algorithms = []
    linked: dict[tuple[str, str], set[int]] = {}  # operation -> statuses of the calls whose ids all came from a link

    class Machine(schema.as_state_machine()):  # type: ignore[misc]
        def before_call(self, case: Any) -> None:
            _with_auth(case, headers)

        def step(self, input: Any) -> Any:  # noqa: A002  (schemathesis' name)
            output = super().step(input)
            operation = input.case.operation
            needs = set(re.findall(r"\{([^}]+)\}", operation.path))
            supplied = {name for _, name in input.applied_parameters if name}
            if input.transition is not None and needs and needs <= supplied:
                linked.setdefault((operation.method.upper(), operation.path), set()).add(output.response.status_code)
            return output

        def validate_response(self, response: Any, case: Any, additional_checks: Any = None, **kwargs: Any) -> None:
            case.validate_response(response, checks=CHECKS, transport_kwargs=kwargs)

    scenarios = STATEFUL_EXAMPLES if caller == "admin" else STATEFUL_EXAMPLES // 2  # most of the gateway's are 403s
    Machine.run(settings=settings(max_examples=scenarios, stateful_step_count=STATEFUL_STEPS, deadline=None,
                                  suppress_health_check=list(HealthCheck), derandomize=True, database=None,
                                  phases=[Phase.generate]))
    # The links supply usable identifiers: no call whose identifiers all came from links answered 404.
    # Which operations a bounded random walk reaches varies with the seed; the static test above checks
    # that the links lead to every one, and this one that the walk gets to a fair share of them.
    expected = {op for op in OPERATIONS if "{" in op[1]} if caller == "admin" else GATEWAY_OPERATIONS
    print(f"{caller}: {len(set(linked) & expected)}/{len(expected)} operations called with linked identifiers; "
          f"not: {sorted(expected - set(linked))}")
    assert {op: statuses for op, statuses in linked.items() if 404 in statuses} == {}
    assert len(set(linked) & expected) >= len(expected) // 2, sorted(expected - set(linked))


# --- 3. the CLI with 4 workers against a real server -------------------------------------------------------


@pytest.fixture
def served(tmp_path: Path, trained: Trained, rc_records: list[dict[str, Any]]) -> Iterator[dict[str, Any]]:
    """A real ``modnn serve`` on its own SQLite file, with the seeded building."""
    url = f"sqlite:///{tmp_path / 'fuzz.db'}"
    env = service_env(url, ADMIN_TOKEN, MODNN_SCHEDULER_IN_PROCESS="false", MODNN_RATE_LIMIT_PER_S="0",
                      MODNN_MAX_BATCH_ROWS=str(MAX_BATCH_ROWS))
    with ServeProcess(env, tmp_path / "serve.log", ready_path="/readyz") as api:
        engine = make_engine(url)
        try:
            yield {"base": api.base, "log": api.log, **seed(engine, trained, rc_records)}
        finally:
            engine.dispose()


# A CPython 3.11 race, not a finding: Hypothesis names a strategy's lambda by parsing its source, and
# parsing in several threads at once (the CLI's workers) can fail with this; the case is then an error.
AST_RACE = "AST constructor recursion depth mismatch"


@pytest.mark.parametrize("caller", ["admin", "gateway"])
def test_schemathesis_cli_with_four_workers_finds_nothing(caller: str, served: dict[str, Any], tmp_path: Path) -> None:
    # As the gateway, every operation too: the admin's answer it 403 (documented), its own ones run for real.
    authorization = f"Bearer {ADMIN_TOKEN}" if caller == "admin" else served["gateway"]["Authorization"]
    config = tmp_path / "schemathesis.toml"
    # The seeded building and its run for every operation that takes them (a model version stays generated,
    # or comes from a link), and the document's links only (as above).
    config.write_text(f'[parameters]\nbuilding_id = "{served["building_id"]}"\nrun_id = "{served["run_id"]}"\n\n'
                      "[phases.stateful.inference]\nalgorithms = []\n")
    report = tmp_path / "report.json"
    args = [
        str(Path(sys.executable).with_name("schemathesis")), "--config-file", str(config), "--no-color",
        "run", f"{served['base']}/openapi.json", "--workers", "4", "--phases", "examples,fuzzing,stateful",
        "--max-examples", str(CLI_EXAMPLES), "--seed", "20", "--suppress-health-check", "all",
        "--checks", ",".join(check.__name__ for check in CHECKS), "--request-timeout", "30",
        "--generation-database", "none", "-H", f"Authorization: {authorization}",
        "--report", "json", "--report-json-path", str(report),
    ]
    env = {**os.environ, "PYTHONPATH": str(REPO), "SCHEMATHESIS_HOOKS": "tests.reliability.fuzz_hooks"}
    result = subprocess.run(args, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    output = result.stdout + result.stderr
    assert report.exists(), output[-6000:]
    outcome = json.loads(report.read_text())
    warnings = {kind: names for kind, names in outcome["warnings"].items() if names}
    block = re.search(r"=+ WARNINGS =+\n(.*?)\n=+ ", output, re.DOTALL)
    print(f"schemathesis as {caller}: {outcome['test_cases']}, operations {outcome['operations']}, warnings {warnings}\n"
          f"{block.group(1) if block else ''}")  # shown with -s, or on failure
    assert outcome["failures"] == [], output[-6000:]
    errors = sum(e["count"] for e in outcome["errors"])
    assert errors <= output.count(AST_RACE), output[-6000:]  # no error but the race above
    assert outcome["complete"] and outcome["test_cases"]["generated"] > 0
    assert "validation_mismatch" not in warnings, output[-6000:]
    # Only 401/403 answers: never one of the caller's own operations (the admin has none of those).
    own = {f"{m} {p}" for m, p in OPERATIONS} if caller == "admin" else {f"{m} {p}" for m, p in GATEWAY_OPERATIONS}
    assert not set(warnings.get("missing_auth", [])) & own, warnings
    assert "internal_error" not in served["log"](), served["log"]()[-4000:]
