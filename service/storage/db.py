"""Engine and session factories, and the one SQLite-specific transaction tweak.

SQLite (the embedded default) runs in WAL mode so readers never wait for the writer.
Its default deferred transactions would let two writers both read, then fail with
"database is locked" when the second tries to upgrade; :func:`begin_write` makes a
session's transaction ``BEGIN IMMEDIATE`` instead, so writers queue on the busy
timeout rather than fail. On Postgres it is a no-op.
"""

from __future__ import annotations

import logging
import select
import sqlite3
import threading
from typing import Any

from sqlalchemy import Connection, Engine, create_engine, event, make_url
from sqlalchemy.exc import DisconnectionError
from sqlalchemy.orm import Session, sessionmaker

logger = logging.getLogger(__name__)

SQLITE_BUSY_TIMEOUT_MS = 10_000
# With a background checkpointer (SqliteCheckpointer) the connections' own automatic checkpoint waits
# for this many WAL pages (40 MiB), a bound should the checkpointer fall behind; SQLite's default is 1000.
SQLITE_AUTOCHECKPOINT_BACKSTOP_PAGES = 10_000
PG_CONNECT_TIMEOUT_S = 5
_IMMEDIATE = "modnn_sqlite_immediate"
_NO_BEGIN = "modnn_sqlite_autocommit"


def make_engine(database_url: str, *, echo: bool = False) -> Engine:
    """Create an engine with the pragmas and pool settings this service relies on."""
    if database_url.startswith("sqlite"):
        engine = create_engine(
            database_url,
            echo=echo,
            # FastAPI runs a request's dependencies and its route in possibly different threads.
            connect_args={"check_same_thread": False, "timeout": SQLITE_BUSY_TIMEOUT_MS / 1000},
        )
        _configure_sqlite(engine)
        return engine
    # connect_timeout: a server that accepts TCP but never answers (overloaded, half a partition) fails a
    # new connection after this many seconds instead of holding a request thread forever (libpq waits
    # without limit by default). A connect_timeout in the URL wins.
    connect_args = {} if "connect_timeout" in make_url(database_url).query else {"connect_timeout": PG_CONNECT_TIMEOUT_S}
    engine = create_engine(database_url, echo=echo, pool_size=10, max_overflow=10, connect_args=connect_args)
    _configure_postgres(engine)
    return engine


def _configure_postgres(engine: Engine) -> None:
    if engine.dialect.driver == "psycopg":
        from service.storage.bulk import register_psycopg_dumpers

        register_psycopg_dumpers()  # the bulk writes' binary arrays, before the engine's first connection
    # A replica survives a Postgres restart (or pg_terminate_backend) without serving one error per
    # pooled connection: a connection the server has closed is replaced at checkout. The server says
    # so on the socket (a FATAL message, then EOF), so the checkout looks there first, without a round
    # trip (a non-blocking poll), and pings only a connection with something unread (SQLAlchemy's
    # pool_pre_ping pings every checkout: a round trip on every decision's session; MySQL's Go
    # driver checks connections the same way).
    @event.listens_for(engine, "checkout")
    def _replace_if_closed_by_server(dbapi_connection: Any, _record: Any, _proxy: Any) -> None:
        if not _has_unread_input(dbapi_connection):
            return
        try:
            engine.dialect.do_ping(dbapi_connection)
            dbapi_connection.rollback()  # the ping's implicit transaction (a NOTIFY had arrived, say)
        except Exception as exc:
            raise DisconnectionError(f"the server closed the connection: {exc}") from exc


def _has_unread_input(dbapi_connection: Any) -> bool:
    """Whether an idle pooled connection's socket has something to read: the server closed it, or sent
    an unsolicited message. A connection whose socket cannot be checked counts as having input."""
    try:
        poller = select.poll()
        poller.register(dbapi_connection.fileno(), select.POLLIN)
        return bool(poller.poll(0))
    except (OSError, ValueError, AttributeError):
        return True


def _configure_sqlite(engine: Engine) -> None:
    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_connection: Any, _record: Any) -> None:
        # Take transaction control away from the sqlite3 module (it would BEGIN lazily and
        # deferred), so the "begin" hook below decides how each transaction starts.
        dbapi_connection.isolation_level = None
        cursor = dbapi_connection.cursor()
        cursor.execute("PRAGMA foreign_keys=ON")
        cursor.execute(f"PRAGMA busy_timeout={SQLITE_BUSY_TIMEOUT_MS}")
        if engine.url.database not in (None, "", ":memory:"):
            cursor.execute("PRAGMA journal_mode=WAL")
            # In WAL mode NORMAL loses no committed transaction on an application crash, only
            # possibly the last ones on power loss; FULL costs an fsync per commit.
            cursor.execute("PRAGMA synchronous=NORMAL")
        cursor.close()

    @event.listens_for(engine, "begin")
    def _on_begin(connection: Any) -> None:
        options = connection.get_execution_options()
        if options.get(_NO_BEGIN, False):
            return  # read_autocommit: each statement its own transaction
        connection.exec_driver_sql("BEGIN IMMEDIATE" if options.get(_IMMEDIATE, False) else "BEGIN")


class SqliteCheckpointer:
    """Moves SQLite's WAL checkpoints off the requests: a daemon thread that runs a PASSIVE checkpoint
    every ``period_s`` on a connection of its own, while the engine's connections checkpoint themselves
    only past SQLITE_AUTOCHECKPOINT_BACKSTOP_PAGES.

    By default the commit that takes the WAL past 1000 pages copies them into the database and syncs
    it, inside that request. A PASSIVE checkpoint takes no lock a reader or a writer waits for, and the
    sqlite3 module releases the GIL while it runs. It changes nothing of what a commit guarantees (the
    WAL is synced as before). A failed checkpoint is logged and the next period tries again; the file
    is never created (opened read-write only).
    """

    @staticmethod
    def applies(engine: Engine, period_s: float) -> bool:
        """Whether ``engine`` and ``period_s`` take a checkpointer: a SQLite database file, a period > 0."""
        return engine.dialect.name == "sqlite" and engine.url.database not in (None, "", ":memory:") and period_s > 0

    def __init__(self, engine: Engine, period_s: float) -> None:
        if not self.applies(engine, period_s):
            raise ValueError("a background checkpoint needs a SQLite database file and a period > 0")
        self._path = str(engine.url.database)
        self._period_s = period_s
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.checkpoints = 0  # checkpoints run (tests, metrics)

        @event.listens_for(engine, "connect")
        def _backstop(dbapi_connection: Any, _record: Any) -> None:
            cursor = dbapi_connection.cursor()
            cursor.execute(f"PRAGMA wal_autocheckpoint={SQLITE_AUTOCHECKPOINT_BACKSTOP_PAGES}")
            cursor.close()

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="modnn-sqlite-checkpoint", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10.0)

    def _run(self) -> None:
        connection: sqlite3.Connection | None = None
        while not self._stop.wait(self._period_s):
            try:
                if connection is None:
                    connection = sqlite3.connect(f"file:{self._path}?mode=rw", uri=True, check_same_thread=False,
                                                 timeout=SQLITE_BUSY_TIMEOUT_MS / 1000)
                connection.execute("PRAGMA wal_checkpoint(PASSIVE)").fetchall()
                self.checkpoints += 1
            except sqlite3.Error as exc:  # the database's state, not a fault of this code: no traceback
                logger.warning("SQLite WAL checkpoint of %s failed (%s); retrying in %g s", self._path, exc,
                               self._period_s)
                if connection is not None:
                    connection.close()
                    connection = None
        if connection is not None:
            connection.close()


def make_sessionmaker(engine: Engine) -> sessionmaker[Session]:
    """Create the session factory (objects stay readable after commit)."""
    return sessionmaker(bind=engine, expire_on_commit=False)


def read_autocommit(session: Session) -> Connection:
    """Start the session as reads in autocommit: each statement sees the data committed when it starts,
    in a transaction of its own (no BEGIN and ROLLBACK around them; on Postgres AUTOCOMMIT, on SQLite no
    BEGIN, which the sqlite3 module then leaves out too). For a unit of work of reads that does not need
    one snapshot across its statements, and that writes nothing; return its connection."""
    if session.get_bind().dialect.name == "sqlite":
        return session.connection(execution_options={_NO_BEGIN: True})
    return session.connection(execution_options={"isolation_level": "AUTOCOMMIT"})


def begin_write(session: Session) -> Connection:
    """Start the session's transaction as a write transaction (``BEGIN IMMEDIATE`` on SQLite); return
    its connection.

    Call it first in a unit of work that reads and then writes. On SQLite a read-only
    transaction already in progress (say, the request's auth lookup) is committed
    first: loaded objects stay usable (``expire_on_commit=False``). On Postgres it only
    returns the session's connection.
    """
    if session.get_bind().dialect.name != "sqlite":
        return session.connection()  # Postgres row locks and unique indexes do the job; no transaction mode to pick
    if session.in_transaction():
        if session.new or session.dirty or session.deleted:
            raise RuntimeError("begin_write() called with unflushed changes in the session")
        session.commit()
    return session.connection(execution_options={_IMMEDIATE: True})
