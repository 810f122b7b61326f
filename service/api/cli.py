"""``modnn serve``: migrate (unless --no-migrate), then run the API with uvicorn."""

from __future__ import annotations

import argparse

from service.cli import add_log_level, configure_and_load_settings


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=8000, help="port (default 8000)")
    parser.add_argument("--no-migrate", action="store_true", help="do not apply migrations before serving")
    parser.add_argument(
        "--no-scheduler",
        action="store_true",
        help="do not run the retraining scheduler and training worker in this process "
        "(overrides MODNN_SCHEDULER_IN_PROCESS; run `modnn scheduler` instead)",
    )
    add_log_level(parser)
    parser.add_argument("--no-access-log", action="store_true", help="do not log every request")


def run(args: argparse.Namespace) -> int:
    settings = configure_and_load_settings(args, "serve")
    if settings is None:
        return 2
    # Imported here so that a settings error answers before the web stack is imported.
    import uvicorn

    from service.api.app import create_app
    from service.storage import migrate

    if args.no_scheduler:
        settings = settings.model_copy(update={"scheduler_in_process": False})
    if not args.no_migrate:
        migrate.upgrade(settings.database_url)
    app = create_app(settings)
    uvicorn.run(
        app,
        host=args.host,
        port=args.port,
        log_level=args.log_level,
        access_log=not args.no_access_log,
        log_config=None,  # keep the logging configured above
    )
    return 0
