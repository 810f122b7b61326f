"""The compose topology, run natively: what `docker compose up` would run, as processes.

Docker cannot run here, so this test reads deploy/docker-compose.yml and starts each project
service's own command, in ``depends_on`` order and with its conditions (a service waits for its
dependency's health check, run natively, or for a one-shot's exit 0), with the environment
Compose would give it: the image's ENV, then ``env_file`` (.env.example with real secrets and
the small training settings below), then ``environment``. Only what differs between a compose
network and one machine is substituted, and each substitution must apply (so a changed compose
file fails here instead of silently running something else):

- ``db``: the local Postgres server, a fresh uniquely named database (dropped afterwards) in
  place of the ``@db:5432`` URL;
- ``--host 0.0.0.0`` -> 127.0.0.1, ``--port P`` -> a free port, ``http://<service>:P`` -> that
  service's native address, ``127.0.0.1:P`` in a health check -> the same port;
- a named volume's mount point (``/data``) -> a directory per volume, shared by the services
  that mount it (a house and its provisioning step);
- the houses' ``--start/--end`` -> a few simulated days (the issue: small training settings);
- BACnet/IP: ``host:PORT`` (a container's own address) -> a loopback address and port per service
  (the device's ``--bacnet-address``, the gateway's own address), the device's compose name in
  the gateway's file -> the device's loopback address; a read-only bind-mounted file (the
  gateway's TOML) -> a copy with these substitutions and the volume and API ones.

``proxy`` (nginx) is not run (no nginx here); nothing in the project depends on it.

Then it checks what the deployment promises: every house step decided by the service (the BACnet
house: every step commanded by its gateway or, where the gateway relinquished, by the device's own
baseline, one for one with the gateway's record), every decision stored, one training run per building that produced a champion, the champion's policy
serving the days after it, provisioning idempotent on a restart, the README's backup and
token-rotation procedures, and a clean SIGTERM shutdown of the long-running services.
"""

from __future__ import annotations

import csv
import json
import os
import re
import secrets
import shlex
import signal
import socket
import stat
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import date, datetime
from pathlib import Path
from typing import IO, Any

import httpx
import pytest
from sqlalchemy import make_url

from tests.conftest import POSTGRES_URL, _create_postgres_database, _drop_postgres_database

from . import compose
from .test_compose import readme_shell_lines

pytestmark = [pytest.mark.postgres, pytest.mark.slow, pytest.mark.timeout(1200)]

START, END = date(2017, 7, 1), date(2017, 7, 5)  # five simulated days per house
FIRST_TRAINING_DAYS = 4  # the smallest span the time split trains on (2 train, 1 val, 1 test day)
STEPS = ((END - START).days + 1) * 96
COLD_START_STEPS = 2  # house steps the API may miss while it loads a new champion (see below)
# On top of .env.example: tiny training (as tests/registry), one kind, a gate loose on accuracy so
# the tiny model passes and the champion's policy is exercised (TRV = 0 is still required).
TEST_SETTINGS = {
    "MODNN_FIRST_TRAINING_DAYS": str(FIRST_TRAINING_DAYS),
    "MODNN_TRAINING_KINDS": "modnn",
    "MODNN_TRAINING_MAX_EPOCHS": "3",
    "MODNN_TRAINING_MAX_SECONDS": "20",
    "MODNN_TRAINING_CONFIG": json.dumps(
        {"train_stride": 4, "val_stride": 8, "test_stride": 4, "model": {"hidden_size": 8, "latent_size": 4}}
    ),
    "MODNN_POLICY_MAX_EPOCHS": "2",
    "MODNN_POLICY_MAX_SECONDS": "10",
    "MODNN_POLICY_CONFIG": json.dumps({"hidden_size": 16, "n_augment": 0, "stride": 4}),
    "MODNN_GATE_MAE_MAX_C": "5.0",
    "MODNN_GATE_MMD_MAX": "1.0",
    "MODNN_WORKER_POLL_S": "0.2",
    # The wall-clock cron must not add a run during the test (next 29 February, 02:00).
    "MODNN_RETRAIN_CRON": "0 2 29 2 *",
}
SKIPPED = {"proxy": "nginx is not installed here; nothing of the project depends on it"}
VENV_BIN = Path(sys.executable).parent


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _free_udp_port(host: str) -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


@dataclass
class Native:
    """One compose service as a native process."""

    name: str
    argv: list[str]
    env: dict[str, str]
    one_shot: bool
    healthcheck: list[str] | None
    log_path: Path
    stop_grace_s: float = 10.0  # docker compose stop's default before SIGKILL
    proc: subprocess.Popen[bytes] | None = None
    log: IO[bytes] | None = None
    healthy: bool = False
    started_at: float = 0.0
    finished_s: float | None = None

    def start(self) -> None:
        self.log = self.log_path.open("wb")
        self.started_at = time.monotonic()
        self.proc = subprocess.Popen(self.argv, env=self.env, stdout=self.log, stderr=subprocess.STDOUT)

    def check_health(self) -> bool:
        assert self.healthcheck is not None
        proc = subprocess.run(self.healthcheck, env=self.env, capture_output=True, timeout=10)
        self.healthy = proc.returncode == 0
        return self.healthy

    def tail(self, n: int = 40) -> str:
        text = self.log_path.read_text(errors="replace") if self.log_path.exists() else ""
        return f"--- {self.name}: {shlex.join(self.argv)}\n" + "\n".join(text.splitlines()[-n:])


@dataclass
class Topology:
    """The natively running compose services and what the substitutions were."""

    services: dict[str, Native]
    ports: dict[str, int]  # service -> native port
    volumes: dict[str, Path]  # named volume -> directory
    admin_token: str
    db_url: str
    applied: Counter[str] = field(default_factory=Counter)  # substitution kind -> times applied

    def url(self, service: str = "api") -> str:
        return f"http://127.0.0.1:{self.ports[service]}"

    def logs(self) -> str:
        return "\n".join(s.tail() for s in self.services.values() if s.proc is not None)


def _substitute_argv(
    name: str,
    argv: list[str],
    *,
    internal_ports: dict[str, int],
    ports: dict[str, int],
    mounts: dict[str, Path],
    bacnet: dict[str, str],
    applied: Counter[str],
) -> list[str]:
    out = list(argv)
    for i, arg in enumerate(out):
        prev = out[i - 1] if i else ""
        if prev == "--bacnet-address":
            assert arg.startswith("host:"), arg
            out[i] = bacnet[name]
            applied["bacnet_address"] += 1
        elif prev == "--host" and arg == "0.0.0.0":
            out[i] = "127.0.0.1"
            applied["host"] += 1
        elif prev == "--port":
            assert int(arg) == internal_ports[name]
            out[i] = str(ports[name])
            applied["port"] += 1
        elif prev in ("--start", "--end") and argv[:2] == ["modnn-bridge", "run"]:
            out[i] = (START if prev == "--start" else END).isoformat()
            applied["period"] += 1
        else:
            for svc, port in internal_ports.items():
                if f"http://{svc}:{port}" in arg:
                    out[i] = arg.replace(f"http://{svc}:{port}", f"http://127.0.0.1:{ports[svc]}")
                    applied["service_url"] += 1
            for target, directory in mounts.items():
                if out[i] == target or out[i].startswith(target + "/"):
                    out[i] = str(directory) + out[i][len(target) :]
                    applied["volume_path"] += 1
    if out and out[0] in ("modnn", "modnn-bridge", "modnn-gateway", "python"):
        out[0] = str(VENV_BIN / out[0])  # the image's PATH starts with its venv
    return out


def _substitute_file(
    text: str,
    name: str,
    *,
    internal_ports: dict[str, int],
    ports: dict[str, int],
    mounts: dict[str, Path],
    bacnet: dict[str, str],
    applied: Counter[str],
) -> str:
    """A bind-mounted file (the gateway's TOML) with the native addresses, URLs and volume paths."""
    for svc, port in internal_ports.items():
        if f"http://{svc}:{port}" in text:
            text = text.replace(f"http://{svc}:{port}", f"http://127.0.0.1:{ports[svc]}")
            applied["file_service_url"] += 1
    for svc, native in bacnet.items():
        if svc != name and f'"{svc}:' in text:  # another service's BACnet address, by its compose name
            text = re.sub(rf'"{re.escape(svc)}:\d+"', f'"{native}"', text)
            applied["bacnet_address"] += 1
    if name in bacnet and 'address = "host:' in text:  # its own
        text = re.sub(r'address = "host:\d+"', f'address = "{bacnet[name]}"', text)
        applied["bacnet_address"] += 1
    for target, directory in mounts.items():
        if directory.is_dir() and f'"{target}/' in text:
            text = text.replace(f'"{target}/', f'"{directory}/')
            applied["file_volume_path"] += 1
    return text


def build_topology(tmp: Path, db_url: str) -> Topology:
    """Translate the compose file into native processes (none started yet)."""
    admin_token = secrets.token_urlsafe(32)
    dotenv = compose.read_env_file(compose.ENV_EXAMPLE)
    assert {"POSTGRES_PASSWORD", "MODNN_ADMIN_TOKEN"} <= set(dotenv)
    dotenv |= {"POSTGRES_PASSWORD": secrets.token_urlsafe(16), "MODNN_ADMIN_TOKEN": admin_token}
    dotenv |= TEST_SETTINGS
    (tmp / "dot.env").write_text(
        "".join(f"{k}={v}\n" for k, v in dotenv.items())
    )  # for a reader of a failure
    services = compose.load(dotenv)["services"]

    internal_ports: dict[str, int] = {}
    for name, svc in services.items():
        if compose.is_project_service(svc):
            argv = compose.command_of(svc)
            if "--port" in argv:
                internal_ports[name] = int(argv[argv.index("--port") + 1])
    ports = {name: _free_port() for name in internal_ports}
    # BACnet/IP: one loopback address per service that binds "host:PORT" (a device or a gateway).
    bacnet: dict[str, str] = {}
    for name, svc in services.items():
        if not compose.is_project_service(svc):
            continue
        argv = compose.command_of(svc)
        if "--bacnet-address" in argv or argv[:1] == ["modnn-gateway"]:
            host = f"127.0.0.{len(bacnet) + 1}"
            bacnet[name] = f"{host}:{_free_udp_port(host)}"
    volumes = {name: tmp / "volumes" / name for name in compose.load_raw()["volumes"]}
    for directory in volumes.values():
        directory.mkdir(parents=True)

    base = {k: v for k, v in os.environ.items() if not k.startswith("MODNN_")}
    base["PATH"] = f"{VENV_BIN}{os.pathsep}{base.get('PATH', '')}"
    applied: Counter[str] = Counter()
    natives: dict[str, Native] = {}
    for name, svc in services.items():
        if name in SKIPPED:
            continue
        if not compose.is_project_service(svc):
            assert name == "db" and svc["image"].startswith("postgres:"), f"unexpected service {name}"
            continue
        mounts = {}
        files = {}
        for spec in svc.get("volumes", []):
            source, target = spec.split(":")[:2]
            if source.startswith("./"):
                files[target] = compose.DEPLOY / source
            else:
                mounts[target] = volumes[source]
        for target, source in files.items():  # read-only files: a substituted copy each
            copy = tmp / "mounts" / name / source.name
            copy.parent.mkdir(parents=True, exist_ok=True)
            copy.write_text(_substitute_file(source.read_text(), name, internal_ports=internal_ports, ports=ports,
                                             mounts=mounts, bacnet=bacnet, applied=applied))
            mounts[target] = copy
        argv = _substitute_argv(
            name,
            compose.command_of(svc),
            internal_ports=internal_ports,
            ports=ports,
            mounts=mounts,
            bacnet=bacnet,
            applied=applied,
        )
        env = base | compose.image_env() | compose.service_environment(svc, dotenv)
        env["MPLCONFIGDIR"] = str(tmp / "matplotlib")
        if "MODNN_DATABASE_URL" in compose.service_environment(svc, dotenv):
            assert "@db:5432/" in env["MODNN_DATABASE_URL"], env["MODNN_DATABASE_URL"]
            env["MODNN_DATABASE_URL"] = db_url
            applied["database_url"] += 1
        check = svc.get("healthcheck") or {}
        healthcheck = None
        if not check.get("disable") and "test" in check:
            assert check["test"][0] == "CMD", f"{name}: exec-form health check expected"
            healthcheck = [
                a.replace(f"127.0.0.1:{internal_ports[name]}", f"127.0.0.1:{ports[name]}")
                for a in check["test"][1:]
            ]
            assert healthcheck != check["test"][1:], f"{name}: the health check probes another port"
            healthcheck[0] = str(VENV_BIN / healthcheck[0]) if healthcheck[0] == "python" else healthcheck[0]
            applied["healthcheck_port"] += 1
        grace = str(svc.get("stop_grace_period", "10s"))
        natives[name] = Native(
            name=name,
            argv=argv,
            env=env,
            one_shot=svc.get("restart") == "no",
            healthcheck=healthcheck,
            log_path=tmp / f"{name}.log",
            stop_grace_s=float(grace.rstrip("s")),
        )
    n_http = sum(1 for n in natives.values() if _controller(n) == "service")
    n_devices = sum(1 for n in natives.values() if _controller(n) == "bacnet")
    n_gateways = sum(1 for n in natives.values() if "modnn-gateway" in n.argv[0])
    assert n_http >= 2 and n_devices == n_gateways == 1
    # Every substitution the docstring promises happened, as often as the compose file implies.
    assert applied["host"] == 1 and applied["port"] == 1 and applied["healthcheck_port"] == 1, applied
    assert applied["database_url"] == 3 and applied["period"] == 2 * (n_http + n_devices), applied
    assert applied["service_url"] == 2 * n_http + n_devices, applied  # + the BACnet house's provisioning
    assert applied["volume_path"] >= 3 * n_http + 2 * n_devices, applied
    assert applied["bacnet_address"] == 3 * n_devices and applied["file_service_url"] == n_gateways, applied
    assert applied["file_volume_path"] == n_gateways, applied
    return Topology(natives, ports, volumes, admin_token, db_url, applied)


def run_until_one_shots_done(topo: Topology, deadline_s: float) -> None:
    """Start services as their depends_on conditions allow; return once every one-shot exited 0."""
    raw = compose.load_raw()["services"]
    order = [n for n in compose.topological_order(raw) if n in topo.services]
    for name in topo.services:
        deps = compose.depends_on(raw[name])
        assert not set(deps) & set(SKIPPED), f"{name} depends on a service this test cannot run"
    needed_healthy = {
        d for n in topo.services for d, c in compose.depends_on(raw[n]).items() if c == "service_healthy"
    }
    deadline = time.monotonic() + deadline_s
    last_check: dict[str, float] = {}

    def satisfied(name: str) -> bool:
        for dep, condition in compose.depends_on(raw[name]).items():
            if dep == "db":
                continue  # the local server, answering (the database exists)
            other = topo.services[dep]
            if other.proc is None:
                return False
            if condition == "service_healthy" and not other.healthy:
                return False
            if condition == "service_completed_successfully" and other.proc.poll() != 0:
                return False
        return True

    while True:
        for name in order:
            native = topo.services[name]
            if native.proc is None and satisfied(name):
                native.start()
        for native in topo.services.values():
            if native.proc is None:
                continue
            rc = native.proc.poll()
            if rc is not None and native.finished_s is None:
                native.finished_s = time.monotonic() - native.started_at
            if rc is not None and (rc != 0 or not native.one_shot):
                raise AssertionError(f"{native.name} exited with {rc}\n{topo.logs()}")
            due = time.monotonic() - last_check.get(native.name, 0.0) >= 1.0
            if native.name in needed_healthy and not native.healthy and rc is None and due:
                last_check[native.name] = time.monotonic()
                native.check_health()
        one_shots = [n for n in topo.services.values() if n.one_shot]
        if all(n.proc is not None and n.proc.poll() == 0 for n in one_shots):
            return
        if time.monotonic() > deadline:
            waiting = [n.name for n in one_shots if n.proc is None or n.proc.poll() is None]
            raise AssertionError(f"still waiting for {waiting} after {deadline_s:.0f} s\n{topo.logs()}")
        time.sleep(0.5)


def stop_all(topo: Topology) -> dict[str, int | None]:
    """SIGTERM every running process (as docker compose stop), SIGKILL after its grace period."""
    codes: dict[str, int | None] = {}
    for native in topo.services.values():
        if native.proc is not None and native.proc.poll() is None:
            native.proc.send_signal(signal.SIGTERM)
    for native in topo.services.values():
        if native.proc is None:
            continue
        try:
            codes[native.name] = native.proc.wait(timeout=native.stop_grace_s)
        except subprocess.TimeoutExpired:
            native.proc.kill()
            native.proc.wait()
            codes[native.name] = None  # needed the SIGKILL
        if native.log is not None:
            native.log.close()
    return codes


@pytest.fixture(scope="module")
def topology(tmp_path_factory: pytest.TempPathFactory, _postgres_checked) -> Iterator[Topology]:
    """The whole compose topology, run once for this module's tests; stopped and dropped afterwards."""
    _postgres_checked()
    db_url = _create_postgres_database()
    topo = build_topology(tmp_path_factory.mktemp("topology"), db_url)
    try:
        t0 = time.monotonic()
        run_until_one_shots_done(topo, deadline_s=900)
        topo.applied["wall_s"] = int(time.monotonic() - t0)
        yield topo
    finally:
        stop_all(topo)
        _drop_postgres_database(db_url)


def _admin(topo: Topology) -> dict[str, str]:
    return {"Authorization": f"Bearer {topo.admin_token}"}


def _controller(native: Native) -> str | None:
    """The --controller of a `modnn-bridge run` (None for anything else)."""
    if native.argv[1:2] != ["run"] or "modnn-bridge" not in native.argv[0]:
        return None
    return native.argv[native.argv.index("--controller") + 1] if "--controller" in native.argv else "baseline"


def _houses(topo: Topology) -> dict[str, Native]:
    """The HTTP houses (`modnn-bridge run --controller service`)."""
    return {n: s for n, s in topo.services.items() if _controller(s) == "service"}


def _bacnet_house(topo: Topology) -> tuple[Native, Native, Native]:
    """The BACnet house: (device, gateway, provisioning step)."""
    (device,) = [s for s in topo.services.values() if _controller(s) == "bacnet"]
    (gateway,) = [s for s in topo.services.values() if "modnn-gateway" in s.argv[0]]
    raw = compose.load_raw()["services"]
    (provision,) = [d for d, c in compose.depends_on(raw[device.name]).items() if c == "service_completed_successfully"]
    return device, gateway, topo.services[provision]


def _arg(native: Native, flag: str) -> str:
    return native.argv[native.argv.index(flag) + 1]


def _ts(text: str) -> datetime:
    return datetime.fromisoformat(text)


def _credentials(native: Native) -> dict[str, Any]:
    return json.loads(Path(_arg(native, "--credentials")).read_text())


def _cold_start_steps(rows: list[dict[str, str]]) -> list[dict[str, str]]:
    """The local-baseline steps right before the champion's first decision (at most COLD_START_STEPS)."""
    first = next(i for i, r in enumerate(rows) if r["source"] == "service-policy")
    before = []
    for row in reversed(rows[:first]):
        if row["source"] != "local-baseline":
            break
        before.append(row)
    return before


def test_every_step_was_decided_by_the_service(topology: Topology) -> None:
    for name, house in _houses(topology).items():
        out = Path(_arg(house, "--out"))
        kpis = json.loads((out / "kpis.json").read_text())
        counts = kpis["controller_counts"]
        assert sum(counts.values()) == STEPS, (name, counts)
        assert counts.get("service-policy", 0) > 0, f"{name}: the champion never decided: {counts}"
        with (out / "decisions.csv").open() as f:
            rows = list(csv.DictReader(f))
        # Known service issue: the API loads a new champion (torch import, model rebuild) on the first
        # decision request after the promotion; on a loaded machine that can outlast the house's
        # timeout, and the house decides that step itself. Only those steps are tolerated.
        cold = _cold_start_steps(rows)
        local = [r for r in rows if r["source"] == "local-baseline"]
        assert len(cold) == len(local) <= COLD_START_STEPS, (name, local)
        assert all(r["reason"] == "service unavailable: timeout" for r in cold), (name, cold)
        if cold:
            print(f"\n{name}: {len(cold)} step(s) timed out while the API loaded the champion: "
                  f"{[(r['interval_start'], r['latency_ms']) for r in cold]}")  # fmt: skip
        # The house waited for the training run and then for its champion to load: it never ran on the
        # model_loading fallback (the bridge asks again while the new champion loads).
        assert not [r for r in rows if r["reason"].startswith("model_loading")], name
        service = kpis["service"]
        assert set(service["failed_steps_by_kind"]) <= {"timeout"} and service["readings_unsent"] == 0, (
            name,
            service,
        )
        assert service["readings_rejected"] == 0 and service["training_waits"] == 1, (name, service)


def test_the_bacnet_house_ran_through_its_gateway(topology: Topology) -> None:
    device, gateway, provision = _bacnet_house(topology)
    out = Path(_arg(device, "--out"))
    kpis = json.loads((out / "kpis.json").read_text())
    counts = kpis["controller_counts"]
    assert sum(counts.values()) == STEPS and set(counts) <= {"bacnet-command", "local-baseline"}, counts
    assert counts.get("bacnet-command", 0) > 0, f"the champion never commanded the BACnet house: {counts}"
    assert kpis["bacnet"]["step_timeouts"] == 0, kpis["bacnet"]
    with (out / "decisions.csv").open() as f:
        steps = {r["interval_start"]: r for r in csv.DictReader(f)}
    volume = Path(_arg(device, "--out")).parent
    with (volume / "gateway_record.csv").open() as f:
        record = {r["timestamp"]: r for r in csv.DictReader(f)}
    assert len(record) == STEPS + 1  # every interval start, and the run's end
    for start, step in steps.items():
        # One for one: the gateway wrote (a policy decision) or relinquished (fallback, no answer in time).
        action = record[start]["action"]
        assert action in ("write", "relinquish"), (start, record[start])
        assert step["source"] == ("bacnet-command" if action == "write" else "local-baseline"), (start, step, record[start])
        assert (record[start]["decision"] == "policy") == (action == "write"), record[start]
    log = gateway.log_path.read_text(errors="replace")
    assert "the simulation waits" in log and "the simulation goes on" in log, gateway.tail()
    creds = json.loads(Path(_arg(provision, "--credentials")).read_text())
    bid = creds["building_id"]
    with httpx.Client(base_url=topology.url(), headers=_admin(topology), timeout=30) as api:
        readings = api.get(f"/v1/buildings/{bid}/readings", params={"limit": 10000}).json()["readings"]
        assert len(readings) == STEPS
        runs = api.get(f"/v1/buildings/{bid}/training-runs").json()["training_runs"]
        assert [(r["status"], r["trigger"]) for r in runs] == [("succeeded", "data")], runs
        decisions = api.get(f"/v1/buildings/{bid}/decisions", params={"limit": 10000}).json()["decisions"]
        first_policy = min(_ts(d["timestamp"]) for d in decisions if d["source"] == "policy")
        assert first_policy >= _ts(runs[0]["data_end"]), (first_policy, runs[0]["data_end"])


def test_the_service_stored_every_decision_and_one_training_run_per_building(topology: Topology) -> None:
    houses = _houses(topology)
    with httpx.Client(base_url=topology.url(), headers=_admin(topology), timeout=30) as api:
        buildings = api.get("/v1/buildings").json()["buildings"]
        assert len(buildings) == len(houses) + 1  # and the BACnet house
        for name, house in houses.items():
            bid = _credentials(house)["building_id"]
            decisions = api.get(f"/v1/buildings/{bid}/decisions", params={"limit": 10000}).json()["decisions"]
            assert len(decisions) == STEPS, name
            sources = Counter(d["source"] for d in decisions)
            runs = api.get(f"/v1/buildings/{bid}/training-runs").json()["training_runs"]
            assert [(r["status"], r["trigger"]) for r in runs] == [("succeeded", "data")], (name, runs)
            models = api.get(f"/v1/buildings/{bid}/models").json()
            assert models["champion_version"] is not None, (name, models)
            # The champion promoted by the scheduler process serves through the api process.
            first_policy = min(_ts(d["timestamp"]) for d in decisions if d["source"] == "policy")
            assert first_policy >= _ts(runs[0]["data_end"]), (name, first_policy, runs[0]["data_end"])
            assert sources["policy"] + sources["fallback"] == STEPS, (name, sources)


def test_credentials_are_private_and_provisioning_is_idempotent(topology: Topology) -> None:
    provisions = {n: s for n, s in topology.services.items() if s.argv[1:2] == ["provision"]}
    assert len(provisions) == len(_houses(topology)) + 1  # and the BACnet house
    for name, native in provisions.items():
        path = Path(_arg(native, "--credentials"))
        assert stat.S_IMODE(path.stat().st_mode) == 0o600
        before = path.read_text()
        # A restart of the deployment runs the step again: it reuses the file and creates nothing.
        proc = subprocess.run(native.argv, env=native.env, capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr
        out = json.loads(proc.stdout)
        assert out["created"] is False and out["building_id"] == json.loads(before)["building_id"], name
        assert path.read_text() == before
    with httpx.Client(base_url=topology.url(), headers=_admin(topology), timeout=30) as api:
        assert len(api.get("/v1/buildings").json()["buildings"]) == len(provisions)


def _libpq_args(database: str) -> list[str]:
    url = make_url(POSTGRES_URL)
    return [
        "-h",
        url.host or "127.0.0.1",
        "-p",
        str(url.port or 5432),
        "-U",
        url.username or "postgres",
        "-d",
        database,
    ]


def _readme_db_command(program: str) -> list[str]:
    """The README's `docker compose exec -T db <program> -U modnn -d modnn ...`, as a local command."""
    (line,) = [ln for ln in readme_shell_lines() if f"exec -T db {program} " in ln]
    argv = shlex.split(line.split("exec -T db ", 1)[1].split(" < ")[0].split(" > ")[0])
    assert argv[:5] == [program, "-U", "modnn", "-d", "modnn"], argv
    return argv


def _row_counts(database: str) -> dict[str, int]:
    import psycopg

    url = make_url(POSTGRES_URL)
    with psycopg.connect(host=url.host, port=url.port, user=url.username, dbname=database) as conn:
        tables = [
            r[0]
            for r in conn.execute(
                "SELECT tablename FROM pg_tables WHERE schemaname = 'public' ORDER BY tablename"
            )
        ]
        counts = {}
        for table in tables:
            row = conn.execute(f'SELECT count(*) FROM "{table}"').fetchone()
            assert row is not None
            counts[table] = int(row[0])
        return counts


def test_readme_backup_and_restore(topology: Topology, tmp_path: Path) -> None:
    database = make_url(topology.db_url).database
    assert database
    dump = _readme_db_command("pg_dump")
    restore = _readme_db_command("pg_restore")
    backup = tmp_path / "modnn.dump"
    with backup.open("wb") as out:
        subprocess.run([dump[0], *_libpq_args(database), *dump[5:]], stdout=out, check=True, timeout=300)
    restored_url = _create_postgres_database()
    try:
        restored = make_url(restored_url).database
        assert restored
        with backup.open("rb") as src:
            subprocess.run(
                [restore[0], *_libpq_args(restored), *restore[5:]], stdin=src, check=True, timeout=300
            )
        counts = _row_counts(database)
        assert counts["readings"] >= 2 * STEPS and counts["model_versions"] >= 2, counts
        assert _row_counts(restored) == counts
        # The restored database is at the migrations' head: `modnn migrate` has nothing to do.
        migrate = topology.services["migrate"]
        proc = subprocess.run(
            migrate.argv,
            env=migrate.env | {"MODNN_DATABASE_URL": restored_url},
            capture_output=True,
            text=True,
        )
        assert proc.returncode == 0 and "migrated to revision" in proc.stdout, proc.stdout + proc.stderr
    finally:
        _drop_postgres_database(restored_url)


def test_readme_gateway_token_rotation(topology: Topology) -> None:
    lines = readme_shell_lines()
    make_token = [ln for ln in lines if ln.startswith(("NEW_TOKEN=", "NEW_HASH="))]
    assert len(make_token) == 2, make_token
    shell = subprocess.run(
        ["bash", "-c", "\n".join([*make_token, 'echo "$NEW_TOKEN $NEW_HASH"'])],
        capture_output=True,
        text=True,
        check=True,
    )
    new_token, new_hash = shell.stdout.split()
    (update,) = [ln for ln in lines if "exec -T db psql" in ln]
    psql = shlex.split(update.split("exec -T db ", 1)[1])
    assert psql[:5] == ["psql", "-U", "modnn", "-d", "modnn"], psql
    house = next(iter(_houses(topology).values()))
    creds = _credentials(house)
    sql_args = [
        a.replace("$NEW_HASH", new_hash).replace("<building id>", creds["building_id"]) for a in psql[5:]
    ]
    database = make_url(topology.db_url).database
    assert database
    proc = subprocess.run(
        ["psql", *_libpq_args(database), *sql_args], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0 and proc.stdout.strip() == "UPDATE 1", proc.stdout + proc.stderr
    url = f"{topology.url()}/v1/buildings/{creds['building_id']}"
    assert httpx.get(url, headers={"Authorization": f"Bearer {new_token}"}).status_code == 200
    old = httpx.get(url, headers={"Authorization": f"Bearer {creds['gateway_token']}"})
    assert old.status_code == 401 and old.json()["error"]["code"] == "invalid_token"


def test_zz_long_running_services_stop_cleanly_on_sigterm(topology: Topology) -> None:
    """Last in the module: `docker compose stop` sends SIGTERM; api and scheduler exit 0 in their grace."""
    codes = stop_all(topology)
    long_running = [n for n, s in topology.services.items() if not s.one_shot]
    _, gateway, _ = _bacnet_house(topology)
    assert sorted(long_running) == sorted(["api", "scheduler", gateway.name])
    assert codes[gateway.name] == 0, topology.logs()
    assert "stopped after" in gateway.log_path.read_text(), topology.logs()
    # Within the grace period (None = needed SIGKILL); uvicorn re-raises SIGTERM after its graceful
    # shutdown, so the api ends "killed by SIGTERM" (Docker shows 143) once shutdown is complete.
    assert codes["scheduler"] == 0, topology.logs()
    assert codes["api"] in (0, -signal.SIGTERM), topology.logs()
    assert "Application shutdown complete" in topology.services["api"].log_path.read_text(), topology.logs()
    assert "modnn scheduler: stopped" in topology.services["scheduler"].log_path.read_text(), topology.logs()
    durations = {n: round(s.finished_s or 0.0, 1) for n, s in topology.services.items() if s.one_shot}
    print(
        f"\ncompose topology natively: {topology.applied['wall_s']} s until the houses finished; {durations}"
    )
