"""deploy/docker-compose.yml, deploy/.env.example and deploy/README.md, checked without Docker.

Structure (the services the testbed needs, their depends_on conditions, healthchecks, volumes),
settings (environment only, every MODNN_* a real Settings field, no secret inline, every
interpolated variable defined in .env.example), and commands (each one parsed by the project's
own argparse parsers, and the README quoting exactly these commands).
"""

from __future__ import annotations

import os
import re
import shlex
from typing import Any

import pytest
from pydantic import ValidationError

from service.config import Settings
from simulator_bridge.weather import bundled_weather_names

from . import compose
from .compose import COMPOSE_FILE, DEPLOY, ENV_EXAMPLE, OPERATIONS, README

SECRET_NAME = re.compile(r"TOKEN|PASSWORD|SECRET|PASSWD|API_KEY|PRIVATE", re.IGNORECASE)
REQUIRED = ("db", "migrate", "api", "scheduler")


def settings_from_environment(env: dict[str, str]) -> Settings:
    """Build Settings the way a container does: from exactly these environment variables."""
    saved = {k: v for k, v in os.environ.items() if k.startswith("MODNN_")}
    try:
        for key in saved:
            del os.environ[key]
        os.environ.update({k: v for k, v in env.items() if k.startswith("MODNN_")})
        return Settings(_env_file=None)  # type: ignore[call-arg]
    finally:
        for key in [k for k in os.environ if k.startswith("MODNN_")]:
            del os.environ[key]
        os.environ.update(saved)


@pytest.fixture(scope="module")
def dotenv() -> dict[str, str]:
    """The .env.example values (what a deployment's .env starts from)."""
    return compose.read_env_file(ENV_EXAMPLE)


@pytest.fixture(scope="module")
def services(dotenv: dict[str, str]) -> dict[str, dict[str, Any]]:
    """The compose services, interpolated from .env.example."""
    return compose.load(dotenv)["services"]


def _runs(services: dict[str, dict[str, Any]], controller: str) -> dict[str, compose.ParsedCommand]:
    found = {}
    for name, svc in services.items():
        if svc.get("command") and compose.command_of(svc)[:2] == ["modnn-bridge", "run"]:
            parsed = compose.parse_command(compose.command_of(svc))
            if parsed.args.controller == controller:
                found[name] = parsed
    return found


@pytest.fixture(scope="module")
def bridges(services: dict[str, dict[str, Any]]) -> dict[str, compose.ParsedCommand]:
    """The bridge services that run a house over HTTP (`modnn-bridge run --controller service`), parsed."""
    return _runs(services, "service")


@pytest.fixture(scope="module")
def bacnet_devices(services: dict[str, dict[str, Any]]) -> dict[str, compose.ParsedCommand]:
    """The houses served as BACnet devices (`modnn-bridge run --controller bacnet`), parsed."""
    return _runs(services, "bacnet")


@pytest.fixture(scope="module")
def gateways(services: dict[str, dict[str, Any]]) -> dict[str, compose.ParsedCommand]:
    """The `modnn-gateway run` services, parsed."""
    return {n: compose.parse_command(compose.command_of(s)) for n, s in services.items()
            if s.get("command") and compose.command_of(s)[:2] == ["modnn-gateway", "run"]}


def test_required_services_and_two_houses(services: dict[str, dict[str, Any]], bridges, bacnet_devices) -> None:
    assert set(REQUIRED) <= set(services), sorted(services)
    assert len(bridges) >= 2, f"at least two houses needed, found {sorted(bridges)}"
    every = [*bridges.values(), *bacnet_devices.values()]
    houses = {(b.args.weather, b.args.seed) for b in every}
    assert len(houses) == len(every), f"houses must differ in climate or seed: {houses}"


def test_a_bacnet_house_beside_the_http_houses(services, bacnet_devices, gateways, tmp_path) -> None:
    """The BACnet house: the device, its gateway (the file it reads: deploy/gateway-*.toml) and its provisioning."""
    from gateway.config import load
    from gateway.house import simulated_house_toml

    assert len(bacnet_devices) == len(gateways) == 1, (sorted(bacnet_devices), sorted(gateways))
    (device_name, device), (gateway_name, gw) = next(iter(bacnet_devices.items())), next(iter(gateways.items()))
    host, port = device.args.bacnet_address.split(":")
    assert host == "host", "the device binds its container's own address"
    assert device.args.bacnet_step_timeout >= 600, "the simulation waits for the gateway (and training)"
    assert device.args.weather in set(bundled_weather_names()) and device.args.start <= device.args.end
    assert device.args.service_url is None and device.args.credentials is None, "the device talks BACnet only"
    # The gateway's file is the repository's, mounted read-only, and the simulated house's mapping.
    mounts = dict(v.rsplit(":", 2)[:2] for v in services[gateway_name]["volumes"] if v.startswith("./"))
    (source,) = [src for src, target in mounts.items() if target == str(gw.args.config)]
    assert f"./{source.removeprefix('./')}:{gw.args.config}:ro" in services[gateway_name]["volumes"]
    text = (DEPLOY / source).read_text()
    assert text == simulated_house_toml(
        device_address=f"{device_name}:{port}", gateway_address="host:47808", service_url="http://api:8000",
        credentials="/data/credentials.json", spool="/data/gateway_unsent_readings.jsonl",
        record="/data/gateway_record.csv", timeout_s=15.0, wait_for_training=True)
    # It loads (credentials and spool on the house's volume, as provisioning writes them).
    (tmp_path / "credentials.json").write_text('{"building_id": "b", "gateway_token": "t", "timezone": "Etc/GMT+7"}')
    (tmp_path / "gw.toml").write_text(text.replace('"/data/', f'"{tmp_path}/'))
    cfg = load(tmp_path / "gw.toml", environ={})
    assert cfg.clock_source == "device" and cfg.wait_for_training and cfg.priority == 10
    assert cfg.service_url == "http://api:8000" and cfg.building_id == "b"
    # Start order and volumes: provisioning first; the gateway needs the API, the device only the building.
    deps_device, deps_gateway = compose.depends_on(services[device_name]), compose.depends_on(services[gateway_name])
    (provision,) = [d for d, c in deps_device.items() if c == "service_completed_successfully"]
    assert compose.command_of(services[provision])[:2] == ["modnn-bridge", "provision"]
    assert deps_gateway == {"api": "service_healthy", provision: "service_completed_successfully"}
    house_volume = services[provision]["volumes"][0]
    assert house_volume in services[device_name]["volumes"] and house_volume in services[gateway_name]["volumes"]
    assert services[device_name]["restart"] == "no" and services[gateway_name]["restart"] == "unless-stopped"


def test_one_image_for_every_project_service(services: dict[str, dict[str, Any]]) -> None:
    project = {n: s for n, s in services.items() if compose.is_project_service(s)}
    assert {"migrate", "api", "scheduler"} <= set(project)
    assert len({s["image"] for s in project.values()}) == 1
    assert {(s["build"]["context"], s["build"]["dockerfile"]) for s in project.values()} == {
        ("..", "Dockerfile")
    }
    assert (DEPLOY / ".." / "Dockerfile").is_file()
    # The torch index is a build argument from the environment, empty by default (no host in the file).
    assert {s["build"]["args"]["TORCH_INDEX_URL"] for s in project.values()} == {""}
    raw = COMPOSE_FILE.read_text()
    assert (
        "${TORCH_INDEX_URL:-}" in raw and "http" not in raw.split("TORCH_INDEX_URL", 1)[1].split("\n", 1)[0]
    )


def test_database_service(services: dict[str, dict[str, Any]]) -> None:
    db = services["db"]
    assert db["image"].startswith("postgres:") and db["image"] != "postgres:latest"
    volume, target = db["volumes"][0].split(":")[:2]
    assert target == "/var/lib/postgresql/data" and not volume.startswith((".", "/")), "a named volume"
    assert "pg_isready" in " ".join(db["healthcheck"]["test"])
    assert db.get("restart") == "unless-stopped"


def test_depends_on_conditions(services: dict[str, dict[str, Any]], bridges) -> None:
    assert compose.depends_on(services["migrate"]) == {"db": "service_healthy"}
    assert compose.depends_on(services["api"]) == {
        "db": "service_healthy",
        "migrate": "service_completed_successfully",
    }
    assert compose.depends_on(services["scheduler"]) == {
        "db": "service_healthy",
        "migrate": "service_completed_successfully",
    }
    for name in bridges:
        deps = compose.depends_on(services[name])
        assert deps.get("api") == "service_healthy", name
        provision = [d for d, c in deps.items() if c == "service_completed_successfully"]
        assert len(provision) == 1, f"{name}: one provisioning step first, got {deps}"
        assert compose.command_of(services[provision[0]])[:2] == ["modnn-bridge", "provision"]
    for name, svc in services.items():
        for dep, condition in compose.depends_on(svc).items():
            assert condition in ("service_healthy", "service_completed_successfully"), (name, dep, condition)
            if condition == "service_healthy":
                assert "test" in services[dep].get("healthcheck", {}), f"{name} waits for {dep}'s healthcheck"
            else:
                assert services[dep].get("restart") == "no", f"{dep} is a one-shot: restart 'no'"
    compose.topological_order(services)  # no cycle, no unknown service


def test_healthchecks(services: dict[str, dict[str, Any]]) -> None:
    api_port = compose.parse_command(compose.command_of(services["api"])).args.port
    test = services["api"]["healthcheck"]["test"]
    assert test[0] == "CMD" and f"http://127.0.0.1:{api_port}/readyz" in " ".join(test)
    for name, svc in services.items():
        check = svc.get("healthcheck")
        assert check, f"{name}: a healthcheck, or healthcheck.disable for a service that serves no HTTP"
        if check.get("disable"):
            # The image's HEALTHCHECK probes modnn serve's port: wrong for these.
            assert compose.is_project_service(svc) and compose.command_of(svc)[:2] != ["modnn", "serve"], name
        else:
            assert check["test"][0] in ("CMD", "CMD-SHELL"), name


def test_one_shots_and_long_running(services: dict[str, dict[str, Any]], bridges) -> None:
    assert services["migrate"]["restart"] == "no"
    assert compose.parse_command(compose.command_of(services["migrate"])).subcommand == "migrate"
    assert services["api"]["restart"] == services["scheduler"]["restart"] == "unless-stopped"
    for name in bridges:
        assert services[name]["restart"] == "no", f"{name} runs its summer once"
    assert int(services["scheduler"]["stop_grace_period"].rstrip("s")) >= 30  # a run goes back to the queue


def test_volumes(services: dict[str, dict[str, Any]], bridges) -> None:
    declared = set(compose.load_raw()["volumes"])
    used = set()
    for name, svc in services.items():
        for spec in svc.get("volumes", []):
            source = spec.split(":")[0]
            if not source.startswith((".", "/")):
                used.add(source)
                assert source in declared, f"{name}: volume {source} is not declared"
            else:
                assert spec.endswith(":ro"), f"{name}: a bind mount from the repo is read-only: {spec}"
                assert (DEPLOY / source).is_file(), spec
    assert used == declared
    # Each house keeps its credentials and outputs on its own volume, shared with its provisioning step.
    house_volumes = [services[n]["volumes"][0].split(":")[0] for n in bridges]
    assert len(set(house_volumes)) == len(house_volumes)
    for name, parsed in bridges.items():
        (provision,) = [d for d, c in compose.depends_on(services[name]).items() if c != "service_healthy"]
        assert services[provision]["volumes"] == services[name]["volumes"]
        target = services[name]["volumes"][0].split(":")[1]
        prov = compose.parse_command(compose.command_of(services[provision]))
        assert prov.args.credentials == parsed.args.credentials
        assert str(parsed.args.credentials).startswith(target + "/") and str(parsed.args.out).startswith(
            target + "/"
        )


def test_every_command_is_a_valid_cli_invocation(services: dict[str, dict[str, Any]]) -> None:
    weather = set(bundled_weather_names())
    api_port = None
    parsed = {}
    for name, svc in services.items():
        if not compose.is_project_service(svc):
            assert "command" not in svc or compose.command_of(svc)[0] not in ("modnn", "modnn-bridge")
            continue
        parsed[name] = compose.parse_command(compose.command_of(svc))
    serve = parsed["api"]
    assert serve.subcommand == "serve" and serve.args.no_migrate and serve.args.no_scheduler
    # Either one keeps the scheduler and training worker out of the API process (--no-scheduler
    # overrides the setting: tests/registry/test_serve_flags.py); Postgres defaults to out as well.
    assert services["api"]["environment"]["MODNN_SCHEDULER_IN_PROCESS"] == "false"
    assert serve.args.host == "0.0.0.0"
    api_port = serve.args.port
    assert parsed["scheduler"].subcommand == "scheduler"
    for name, p in parsed.items():
        if p.program == "modnn-gateway":
            assert p.subcommand == "run" and p.args.config is not None, name
            continue
        if p.program != "modnn-bridge":
            continue
        if p.subcommand == "run" and p.args.controller == "bacnet":
            assert p.args.bacnet_address and p.args.service_url is None, f"{name}: the device talks BACnet only"
            assert p.args.weather in weather and p.args.start <= p.args.end, name
            continue
        assert p.args.service_url == f"http://api:{api_port}", f"{name} talks to the api service"
        if p.subcommand == "run":
            assert p.args.controller == "service" and p.args.credentials is not None, name
            assert p.args.token is None and p.args.building_id is None, (
                f"{name}: no credential on the command line"
            )
            assert p.args.weather in weather and p.args.start <= p.args.end, name
            assert p.args.wait_for_training, f"{name}: the simulation waits for training (simulated time)"
        else:
            assert p.subcommand == "provision"
            assert p.args.admin_token_env in compose.service_environment(services[name], {}), name


def test_settings_by_environment_only(services: dict[str, dict[str, Any]], dotenv: dict[str, str]) -> None:
    fields = compose.settings_env_names()
    for key in dotenv:
        if key.startswith("MODNN_"):
            assert key in fields, f".env.example: {key} is not a Settings field"
    for name, svc in services.items():
        env = compose.service_environment(svc, dotenv)
        for key in env:
            if key.startswith("MODNN_"):
                assert key in fields, f"{name}: {key} is not a Settings field"
        if name in ("migrate", "api", "scheduler"):
            assert compose.env_files(svc) == [".env"], f"{name} reads deploy/.env"
            assert (
                env["MODNN_DATABASE_URL"].startswith("postgresql://")
                and "@db:5432/" in env["MODNN_DATABASE_URL"]
            )
            # The service reads this environment (as the container's) once the placeholder token is replaced.
            settings_from_environment(env | {"MODNN_ADMIN_TOKEN": "a-real-token-of-enough-length-0123456789"})
    # Every variable the file interpolates is defined in .env.example or has a default.
    raw = COMPOSE_FILE.read_text()
    for var in compose.variables(raw):
        has_default = re.search(r"\$\{" + var + r":?-", raw)
        assert var in dotenv or has_default, f"${{{var}}} is neither in .env.example nor defaulted"
    required = set(re.findall(r"\$\{([A-Z_]+):\?", raw))
    assert {"POSTGRES_PASSWORD", "MODNN_ADMIN_TOKEN"} <= required  # compose refuses to start without them
    with pytest.raises(compose.InterpolationError, match="POSTGRES_PASSWORD"):
        compose.load({k: v for k, v in dotenv.items() if k != "POSTGRES_PASSWORD"})


def test_no_secret_inline(services: dict[str, dict[str, Any]]) -> None:
    raw_services = compose.load_raw()["services"]
    for name, svc in raw_services.items():
        environment = svc.get("environment") or {}
        for key, value in environment.items():
            text = str(value)
            if SECRET_NAME.search(key):
                assert re.fullmatch(r"\$\{[A-Z_]+(:\?[^}]*)?\}", text), f"{name}: {key} must come from .env"
            if "://" in text and "@" in text:  # a URL with credentials
                userinfo = text.split("://", 1)[1].split("@", 1)[0]
                assert ":" not in userinfo or "${" in userinfo.split(":", 1)[1], (
                    f"{name}: password inline in {key}"
                )
        command = " ".join(compose.command_of(svc)) if svc.get("command") else ""
        assert "--token" not in command.split() and "mgw_" not in command, (
            f"{name}: token on the command line"
        )
    # The provisioning step gets the admin token; a running house or gateway never does.
    for name, svc in services.items():
        env = compose.service_environment(svc, {})
        if svc.get("command") and compose.command_of(svc)[:2] in (["modnn-bridge", "run"], ["modnn-gateway", "run"]):
            assert not any(SECRET_NAME.search(k) for k in env), f"{name} needs no secret"
            assert not compose.env_files(svc), f"{name}: no env_file (it would carry the admin token)"


def test_env_example_is_placeholders_refused_in_production(dotenv: dict[str, str]) -> None:
    assert dotenv["MODNN_ENV"] == "production"
    for key, value in dotenv.items():
        if SECRET_NAME.search(key):
            assert value in ("change-me", "changethis"), f"{key}: .env.example holds placeholders only"
    with pytest.raises(ValidationError, match="MODNN_ADMIN_TOKEN is missing, a placeholder"):
        settings_from_environment(dotenv)
    assert ".env" in (DEPLOY / ".gitignore").read_text().split()
    assert ".env" in (DEPLOY / ".." / ".dockerignore").read_text().replace("**/", "").split()


def readme_shell_lines() -> list[str]:
    """Every shell line of the fenced code blocks of deploy/README.md and docs/operations.md (comments dropped)."""
    text = README.read_text(encoding="utf-8") + "\n" + OPERATIONS.read_text(encoding="utf-8")
    lines = []
    for block in re.findall(r"```(?:bash|sh)?\n(.*?)\s*```", text, flags=re.S):
        for line in block.splitlines():
            line = line.split("   # ", 1)[0].strip()
            if line and not line.startswith("#"):
                lines.append(line)
    return lines


def _readme_commands(program: str, service_names: set[str]) -> list[list[str]]:
    """Every `program ...` invocation in the README's code blocks: at the start of a line, after an
    environment assignment, or after the service name of `docker compose run/exec`."""
    found = []
    for line in readme_shell_lines():
        argv = shlex.split(line)
        for i, word in enumerate(argv):
            before = argv[:i]
            if word == program and (
                all(re.fullmatch(r"[A-Z_]+=.*", w) for w in before)
                or before[-1:]
                and before[-1] in service_names
            ):
                found.append(argv[i:])
    return found


def test_readme_quotes_the_compose_commands(services: dict[str, dict[str, Any]]) -> None:
    """deploy/README.md's table of service commands is the compose file's, word for word."""
    text = README.read_text(encoding="utf-8")
    table = dict(re.findall(r"^\| `([a-z-]+)` \| `([^`]+)` \|", text, flags=re.M))
    project = {n: s for n, s in services.items() if compose.is_project_service(s)}
    assert set(table) == set(project), f"README table {sorted(table)} vs compose {sorted(project)}"
    for name, svc in project.items():
        assert shlex.split(table[name]) == compose.command_of(svc), name


@pytest.mark.parametrize("program", ["modnn", "modnn-bridge", "modnn-gateway"])
def test_readme_commands_parse(program: str, services: dict[str, dict[str, Any]]) -> None:
    commands = _readme_commands(program, set(services))
    assert commands, f"deploy/README.md and docs/operations.md show no {program} command"
    for argv in commands:
        # Stop at shell operators (pipes, redirections, &&).
        for stop in ("|", ">", "&&", ";"):
            if stop in argv:
                argv = argv[: argv.index(stop)]
        if argv[-1:] in (["--help"], ["-h"]):
            continue
        compose.parse_command(argv)
