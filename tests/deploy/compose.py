"""Read deploy/docker-compose.yml the way Docker Compose does, for the tests that cannot run Docker.

Only what this project's compose file uses: YAML with merge keys (PyYAML's safe loader),
``${VAR}``, ``${VAR:-default}``, ``${VAR-default}``, ``${VAR:?message}``, ``${VAR?message}``
and ``$$`` interpolation, an ``env_file`` of ``KEY=VALUE`` lines, and ``environment`` (a
mapping) that wins over the env file, as in Compose.

It also turns a compose command into the project's own argparse result
(:func:`parse_command`), so a test can tell that a service runs a real CLI invocation.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import io
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"
COMPOSE_FILE = DEPLOY / "docker-compose.yml"
ENV_EXAMPLE = DEPLOY / ".env.example"
README = DEPLOY / "README.md"
# The operator's page: the backup, restore, token-rotation and scaling procedures for this deployment.
OPERATIONS = ROOT / "docs" / "operations.md"

_VAR = re.compile(
    r"\$\$|\$\{(?P<name>[A-Za-z_][A-Za-z0-9_]*)(?:(?P<op>:?[-?])(?P<arg>[^}]*))?\}|\$(?P<bare>[A-Za-z_]\w*)"
)


class InterpolationError(ValueError):
    """A required variable is missing (``${VAR:?message}``), as ``docker compose config`` would fail."""


def read_env_file(path: Path) -> dict[str, str]:
    """Parse a ``KEY=VALUE`` env file (blank lines and ``#`` comment lines skipped; no quotes used here)."""
    values: dict[str, str] = {}
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        key, sep, value = stripped.partition("=")
        if not sep or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", key):
            raise ValueError(f"{path.name}:{n}: not KEY=VALUE: {line!r}")
        values[key] = value
    return values


def interpolate(text: str, env: Mapping[str, str]) -> str:
    """Substitute ``${...}`` references in one string, as Compose does."""

    def one(m: re.Match[str]) -> str:
        if m.group(0) == "$$":
            return "$"
        name = m.group("name") or m.group("bare")
        op, arg = m.group("op"), m.group("arg") or ""
        value = env.get(name)
        unset_or_empty = value is None or (op is not None and op.startswith(":") and value == "")
        if op in ("-", ":-"):
            return arg if unset_or_empty else str(value)
        if op in ("?", ":?"):
            if unset_or_empty:
                raise InterpolationError(f"required variable {name} is missing: {arg}")
            return str(value)
        return "" if value is None else str(value)

    return _VAR.sub(one, text)


def variables(text: str) -> set[str]:
    """Return the names of every variable the text references (``${X}`` or ``$X``)."""
    return {m.group("name") or m.group("bare") for m in _VAR.finditer(text) if m.group(0) != "$$"}


def _deep(value: Any, env: Mapping[str, str]) -> Any:
    if isinstance(value, str):
        return interpolate(value, env)
    if isinstance(value, list):
        return [_deep(v, env) for v in value]
    if isinstance(value, dict):
        return {k: _deep(v, env) for k, v in value.items()}
    return value


def load_raw() -> dict[str, Any]:
    """The compose file as YAML (merge keys applied, nothing interpolated)."""
    return yaml.safe_load(COMPOSE_FILE.read_text(encoding="utf-8"))


def load(env: Mapping[str, str]) -> dict[str, Any]:
    """The compose file with every ``${...}`` interpolated from ``env`` (the deployment's .env)."""
    return _deep(load_raw(), env)


def depends_on(service: Mapping[str, Any]) -> dict[str, str]:
    """Return ``{dependency: condition}`` (the short list form means ``service_started``)."""
    deps = service.get("depends_on") or {}
    if isinstance(deps, list):
        return dict.fromkeys(deps, "service_started")
    return {name: (spec or {}).get("condition", "service_started") for name, spec in deps.items()}


def env_files(service: Mapping[str, Any]) -> list[str]:
    """Return the service's env_file entries as paths relative to deploy/."""
    value = service.get("env_file") or []
    items = [value] if isinstance(value, str | dict) else list(value)
    return [item["path"] if isinstance(item, dict) else item for item in items]


def service_environment(service: Mapping[str, Any], dotenv: Mapping[str, str]) -> dict[str, str]:
    """The container environment Compose gives a service: env_file values, then ``environment``.

    ``dotenv`` stands in for every env_file (this project has one, ``.env``); ``service`` must be
    interpolated already.
    """
    result: dict[str, str] = {}
    for name in env_files(service):
        assert name == ".env", f"unexpected env_file {name!r}"
        result.update(dotenv)
    environment = service.get("environment") or {}
    if isinstance(environment, list):
        environment = dict(
            item.split("=", 1) if "=" in item else (item, dotenv.get(item, "")) for item in environment
        )
    result.update({k: "" if v is None else str(v) for k, v in environment.items()})
    return result


def is_project_service(service: Mapping[str, Any]) -> bool:
    """Tell whether the service runs this project's image (it is built from the Dockerfile)."""
    return "build" in service


def command_of(service: Mapping[str, Any]) -> list[str]:
    """Return the command as an argv list (this project writes list form only)."""
    command = service.get("command")
    assert isinstance(command, list) and all(isinstance(a, str) for a in command), (
        f"command must be a list of strings (exec form), got {command!r}"
    )
    return list(command)


@dataclass(frozen=True)
class ParsedCommand:
    """A compose command parsed by the project's own argparse parser."""

    program: str  # "modnn", "modnn-bridge" or "modnn-gateway"
    subcommand: str  # e.g. "serve", "run"
    args: argparse.Namespace


class InvalidCommand(AssertionError):
    """The command is not a valid CLI invocation of this project (the parser's own message attached)."""


def _parse(parser: argparse.ArgumentParser, argv: list[str], shown: str) -> argparse.Namespace:
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            return parser.parse_args(argv)
    except SystemExit as exc:
        raise InvalidCommand(f"{shown}: {err.getvalue().strip() or f'exit {exc.code}'}") from None


def parse_command(argv: list[str]) -> ParsedCommand:
    """Parse a command with ``service.cli``'s sub-command parsers, ``simulator_bridge.cli``'s or ``gateway.cli``'s."""
    shown = " ".join(argv)
    if not argv:
        raise InvalidCommand("empty command")
    if argv[0] == "modnn":
        from service.cli import COMMANDS

        if len(argv) < 2 or argv[1] not in COMMANDS:
            raise InvalidCommand(f"{shown}: unknown modnn command; valid: {', '.join(COMMANDS)}")
        module_name, help_ = COMMANDS[argv[1]]
        parser = argparse.ArgumentParser(prog=f"modnn {argv[1]}", description=help_)
        importlib.import_module(module_name).add_arguments(parser)
        return ParsedCommand("modnn", argv[1], _parse(parser, argv[2:], shown))
    if argv[0] == "modnn-bridge":
        from simulator_bridge.cli import build_parser

        args = _parse(build_parser(), argv[1:], shown)
        return ParsedCommand("modnn-bridge", args.command, args)
    if argv[0] == "modnn-gateway":
        from gateway.cli import build_parser as gateway_parser

        args = _parse(gateway_parser(), argv[1:], shown)
        return ParsedCommand("modnn-gateway", args.command, args)
    raise InvalidCommand(f"{shown}: not a command of this project (modnn, modnn-bridge, modnn-gateway)")


def settings_env_names() -> set[str]:
    """Return every ``MODNN_<FIELD>`` name the service's Settings reads."""
    from service.config import Settings

    prefix = Settings.model_config.get("env_prefix", "")
    return {f"{prefix}{name}".upper() for name in Settings.model_fields}


def topological_order(services: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """Return the services in an order where every dependency comes first (ValueError on a cycle)."""
    order: list[str] = []
    state: dict[str, str] = {}

    def visit(name: str, path: tuple[str, ...]) -> None:
        if state.get(name) == "done":
            return
        if state.get(name) == "visiting":
            raise ValueError(f"depends_on cycle: {' -> '.join((*path, name))}")
        if name not in services:
            raise ValueError(f"{path[-1] if path else '?'} depends on unknown service {name!r}")
        state[name] = "visiting"
        for dep in depends_on(services[name]):
            visit(dep, (*path, name))
        state[name] = "done"
        order.append(name)

    for name in services:
        visit(name, ())
    return order


DOCKERFILE = ROOT / "Dockerfile"


def image_env() -> dict[str, str]:
    """Return the ENV of the Dockerfile's final stage (what every container starts with), PATH aside."""
    import shlex

    text = re.sub(r"\\\n", " ", DOCKERFILE.read_text(encoding="utf-8"))
    env: dict[str, str] = {}
    for line in text.splitlines():
        word, _, rest = line.strip().partition(" ")
        if word.upper() == "FROM":
            env = {}  # a new stage starts empty
        elif word.upper() == "ENV":
            for item in shlex.split(rest):
                key, _, value = item.partition("=")
                if key != "PATH":
                    env[key] = value
    return env
