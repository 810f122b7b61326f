"""The ``modnn`` command line.

Each sub-command lives next to its domain in a module that defines
``add_arguments(parser)`` and ``run(args) -> int``; this file only dispatches,
and imports a sub-command's module only when that sub-command is run (so
``modnn migrate`` does not pay for importing torch).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from service.config import Settings

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "train": ("service.ml.cli_train", "Train a ModNN or LSTM model offline from a readings CSV."),
    "migrate": ("service.storage.cli", "Apply the database migrations (Alembic) and exit."),
    "serve": ("service.api.cli", "Run the HTTP API (uvicorn); migrates first unless --no-migrate."),
    "scheduler": ("service.domain.cli_scheduler", "Run the retraining scheduler / training worker."),
    "demo": ("service.demo", "Closed-loop virtual testbed: EnergyPlus through the service for a summer."),
}


def add_log_level(parser: argparse.ArgumentParser) -> None:
    """The ``--log-level`` option of the long-running commands (``serve``, ``scheduler``)."""
    parser.add_argument(
        "--log-level",
        default="info",
        choices=["critical", "error", "warning", "info", "debug"],
        help="log level",
    )


def configure_and_load_settings(args: argparse.Namespace, command: str) -> Settings | None:
    """Configure logging at ``args.log_level`` and read the settings; None (after saying why on
    stderr, as ``modnn <command>: invalid settings: ...``) if they are invalid."""
    from pydantic import ValidationError

    from service.config import Settings

    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return Settings()
    except ValidationError as exc:
        print(f"modnn {command}: invalid settings:\n{exc}", file=sys.stderr)
        return None


def _usage() -> str:
    lines = ["usage: modnn <command> [options]", "", "commands:"]
    lines += [f"  {name:<10} {help_}" for name, (_, help_) in COMMANDS.items()]
    lines += ["", "Run 'modnn <command> --help' for a command's options."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"modnn: unknown command {name!r}; valid commands: {', '.join(COMMANDS)}", file=sys.stderr)
        return 2
    module_name, help_ = COMMANDS[name]
    module = importlib.import_module(module_name)
    parser = argparse.ArgumentParser(prog=f"modnn {name}", description=help_)
    module.add_arguments(parser)
    args = parser.parse_args(rest)
    return int(module.run(args) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
