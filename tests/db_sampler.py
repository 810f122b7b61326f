"""A thread that reads the database every few tenths of a second while a test's load runs."""

from __future__ import annotations

import threading

from sqlalchemy import Connection, create_engine


class DbSampler(threading.Thread):
    """Calls :meth:`sample` on one connection every ``every_s`` until :meth:`stop`, each time on a
    fresh snapshot (rolled back after), and counts the samples."""

    def __init__(self, url: str, every_s: float) -> None:
        super().__init__(daemon=True)
        self.engine = create_engine(url)
        self.every_s = every_s
        self.stop_event = threading.Event()
        self.samples = 0

    def sample(self, conn: Connection) -> None:
        raise NotImplementedError

    def run(self) -> None:
        with self.engine.connect() as conn:
            while not self.stop_event.is_set():
                self.sample(conn)
                conn.rollback()  # a fresh snapshot next time
                self.samples += 1
                self.stop_event.wait(self.every_s)

    def stop(self) -> None:
        self.stop_event.set()
        self.join(10)
        self.engine.dispose()
