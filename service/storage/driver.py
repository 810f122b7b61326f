"""Hot-path reads on the DBAPI cursor: a Core statement compiled once per dialect, plain tuples back.

SQLAlchemy's execution of a cached statement costs a fraction of a millisecond of Python per call,
and its Row objects cost far more than the driver's tuples when the rows go straight into a numpy
array (docs/benchmarks.md "Measurements behind the design"). The
decision, asked every 15 minutes by every building and answered in a few milliseconds, reads
through :class:`DriverStatement` instead: the SQL is still the Core statement's, compiled by
SQLAlchemy for the connection's dialect (bind casts, paramstyle, the types' bind processors), and
a driver error is raised as SQLAlchemy's ``DBAPIError`` (a lost connection invalidated first), so
the API's error mapping (503 for an unavailable database) and the pool's recovery are unchanged;
the engine's ``before_cursor_execute`` / ``after_cursor_execute`` listeners run as for any statement
(with no execution context). The ingestion paths' reads (``rows(typed=True)``: values converted as
SQLAlchemy's execution converts them) and bulk writes (:func:`execute`, service.storage.bulk) run
the same way.

:func:`epoch_seconds` selects a timestamp column as epoch seconds (a float), so a read that feeds
arrays parses no timestamps in Python.
"""

from __future__ import annotations

import sqlite3
from typing import Any

from sqlalchemy import Float
from sqlalchemy.engine import Connection, Dialect
from sqlalchemy.exc import DBAPIError
from sqlalchemy.ext.compiler import compiles
from sqlalchemy.sql import ColumnElement
from sqlalchemy.sql.compiler import SQLCompiler
from sqlalchemy.sql.functions import FunctionElement


class epoch_seconds(FunctionElement[float]):  # noqa: N801  (an SQL function, named like one)
    """``column`` (a UTC timestamp column) as seconds since the epoch: for timestamps in whole seconds
    (the 15-minute grid); SQLite drops a fraction of a second, Postgres keeps it."""

    type = Float()
    name = "epoch_seconds"
    inherit_cache = True


# unixepoch() (SQLite 3.38+) parses the text in a third less time than strftime('%s'); the same integers.
_UNIXEPOCH = sqlite3.sqlite_version_info >= (3, 38, 0)


@compiles(epoch_seconds, "sqlite")
def _epoch_sqlite(element: epoch_seconds, compiler: SQLCompiler, **kw: Any) -> str:
    # Stored as naive UTC text ('YYYY-MM-DD HH:MM:SS.ffffff'): whole seconds, exact (the fraction is
    # dropped; the grid timestamps this reads have none).
    (column,) = element.clauses
    if _UNIXEPOCH:
        return f"unixepoch({compiler.process(column, **kw)})"
    return f"CAST(strftime('%s', {compiler.process(column, **kw)}) AS INTEGER)"


@compiles(epoch_seconds, "postgresql")
def _epoch_postgresql(element: epoch_seconds, compiler: SQLCompiler, **kw: Any) -> str:
    (column,) = element.clauses
    return f"CAST(EXTRACT(EPOCH FROM {compiler.process(column, **kw)}) AS DOUBLE PRECISION)"


class _Compiled:
    __slots__ = ("converters", "literals", "names", "positional", "processors", "sql", "types")

    def __init__(self, statement: ColumnElement[Any] | Any, dialect: Dialect) -> None:
        compiled = statement.compile(dialect=dialect)
        self.sql: str = compiled.string
        self.positional = bool(dialect.positional)
        binds = compiled.binds
        # The bound parameters the statement carries itself (literals), by name; the caller's fill the rest.
        self.literals = {name: bp.value for name, bp in binds.items() if not bp.required and bp.callable is None}
        self.processors = {
            name: proc for name, bp in binds.items() if (proc := bp.type.dialect_impl(dialect).bind_processor(dialect)) is not None
        }
        self.names: list[str] = list(compiled.positiontup or ()) if self.positional else list(binds)
        self.types = [column.type for column in statement.selected_columns]
        # (position, processor) of the result columns SQLAlchemy's own execution would convert (a UTCDateTime
        # column's aware datetimes), for ``rows(typed=True)``; found at the first such execution, with the
        # driver's type codes (what the column processors are chosen by).
        self.converters: list[tuple[int, Any]] | None = None

    def converters_for(self, dialect: Dialect, description: Any) -> list[tuple[int, Any]]:
        if self.converters is None:
            self.converters = [
                (i, proc) for i, (type_, column) in enumerate(zip(self.types, description, strict=True))
                if (proc := type_._cached_result_processor(dialect, column[1])) is not None
            ]
        return self.converters


class DriverStatement:
    """A Core SELECT run on the DBAPI cursor of a SQLAlchemy connection; :meth:`rows` gives tuples."""

    def __init__(self, statement: Any) -> None:
        self.statement = statement
        self._compiled: dict[str, _Compiled] = {}

    def compiled(self, dialect: Dialect) -> _Compiled:
        key = dialect.name
        entry = self._compiled.get(key)
        if entry is None:
            entry = self._compiled[key] = _Compiled(self.statement, dialect)
        return entry

    def rows(self, connection: Connection, params: dict[str, Any], *, typed: bool = False) -> list[tuple[Any, ...]]:
        """Execute with ``params`` (by bind name; the statement's literals need none) and fetch all.

        ``typed``: each value converted by its column type's result processor, as a Core execution gives
        it (a UTCDateTime column as an aware UTC datetime on SQLite too); else as the driver gives it.
        """
        dialect = connection.dialect
        c = self.compiled(dialect)
        values = {**c.literals, **params}
        for name, proc in c.processors.items():
            values[name] = proc(values[name])
        args: Any = tuple(values[name] for name in c.names) if c.positional else values
        _, description, rows = _run(connection, c.sql, args, fetch=True)
        converters = c.converters_for(dialect, description) if typed and rows else None
        if converters:
            out = []
            for row in rows:
                values_ = list(row)
                for i, proc in converters:
                    if values_[i] is not None:
                        values_[i] = proc(values_[i])
                out.append(tuple(values_))
            rows = out
        return rows


def execute(connection: Connection, sql: str, parameters: Any, *, many: bool = False) -> int:
    """Run ``sql`` (in the driver's paramstyle) on the connection's DBAPI cursor, in its transaction:
    ``parameters`` one set, or with ``many`` a sequence of sets (``executemany``); return the rowcount.

    The bulk writes' execution (service.storage.bulk): what ``exec_driver_sql`` does, the engine's cursor
    events and SQLAlchemy's errors included, without its execution context (Python on every statement).
    """
    rowcount, _, _ = _run(connection, sql, parameters, many=many)
    return rowcount


def _run(
    connection: Connection, sql: str, args: Any, *, many: bool = False, fetch: bool = False
) -> tuple[int, Any, list[Any]]:
    """Execute on a new cursor of the connection's DBAPI connection: (rowcount, description, the rows if
    ``fetch``).

    The engine's cursor events see the statement (logging, tracing, tests that count statements), with no
    execution context (None), as for a driver-level call; a driver error is raised as SQLAlchemy's
    ``DBAPIError`` (its subclass: IntegrityError, OperationalError, ...), a lost connection invalidated
    first, so the API's error mapping (503 for an unavailable database) and the pool's recovery hold.
    """
    dialect = connection.dialect
    fairy = connection.connection  # the pool's connection, in the session's transaction
    cursor = fairy.cursor()
    statement = sql
    dispatch = connection.dispatch
    try:
        for before in dispatch.before_cursor_execute:
            statement, args = before(connection, cursor, statement, args, None, many)
        if many:
            cursor.executemany(statement, args)
        else:
            cursor.execute(statement, args)
        for after in dispatch.after_cursor_execute:
            after(connection, cursor, statement, args, None, many)
        rows = cursor.fetchall() if fetch else []
        return int(cursor.rowcount), cursor.description, rows
    except dialect.loaded_dbapi.Error as exc:
        lost = dialect.is_disconnect(exc, fairy, cursor)
        if lost:
            connection.invalidate(exc)
        raise DBAPIError.instance(
            sql, args, exc, dialect.loaded_dbapi.Error, connection_invalidated=lost, dialect=dialect
        ) from exc
    finally:
        cursor.close()
