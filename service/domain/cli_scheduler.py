"""``modnn scheduler``: the retraining triggers and a training worker, in their own process.

Blocks until SIGTERM or SIGINT, then shuts down cleanly: the jobs stop, a run in progress is
terminated and handed back to the queue for another worker. Any number of these may run
against one Postgres database (see service.domain.scheduler).
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from types import FrameType

from service.cli import add_log_level, configure_and_load_settings


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--no-worker", action="store_true", help="only queue runs; do not execute any")
    parser.add_argument("--no-triggers", action="store_true", help="only execute queued runs; queue none")
    add_log_level(parser)


def run(args: argparse.Namespace) -> int:
    settings = configure_and_load_settings(args, "scheduler")
    if settings is None:
        return 2
    from service.domain.scheduler import Scheduler
    from service.storage import migrate
    from service.storage.db import make_engine, make_sessionmaker

    engine = make_engine(settings.database_url)
    try:
        if not migrate.is_at_head(engine):
            print("modnn scheduler: the database is not migrated to head; run 'modnn migrate'", file=sys.stderr)
            return 2
        stop = threading.Event()

        def on_signal(signum: int, _frame: FrameType | None) -> None:
            logging.getLogger(__name__).info("received %s; shutting down", signal.Signals(signum).name)
            stop.set()

        signal.signal(signal.SIGTERM, on_signal)
        signal.signal(signal.SIGINT, on_signal)
        scheduler = Scheduler(
            settings, make_sessionmaker(engine), run_worker=not args.no_worker, run_triggers=not args.no_triggers
        )
        scheduler.start()
        print("modnn scheduler: running; SIGTERM or Ctrl-C stops it", file=sys.stderr, flush=True)
        while not stop.wait(1.0):
            pass
        scheduler.shutdown()
        print("modnn scheduler: stopped", file=sys.stderr, flush=True)
        return 0
    finally:
        engine.dispose()
