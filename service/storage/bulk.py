"""Bulk writes at driver level, for ingestion paths where SQLAlchemy's per-row work dominates.

For a 1000-row readings batch ``session.execute(insert(table), dicts)`` spends most of its
time building and processing per-row parameters, not in the driver. These helpers convert values with the column type's own bind processor (so stored
values are identical to what the ORM writes and compares against) and hand the
driver one statement, on the DBAPI cursor (``service.storage.driver.execute``: SQLAlchemy's errors
and cursor events, without its per-statement execution context):

- Postgres: one ``INSERT ... SELECT FROM unnest(<arrays>)`` / ``UPDATE ... FROM unnest(...)``,
  one round trip whatever the row count. With psycopg (3), float and datetime columns go as
  binary ``float8[]`` / ``timestamptz[]`` parameters built by numpy (:class:`PgBinaryArray`:
  the server neither parses text nor rounds; a 1000-row batch's arrays in ~0.5 ms against ~3 ms
  as text); strings, and every column with another driver, as array literals built with
  ``str.join`` (floats by ``repr``, which round-trips exactly; datetimes by ``isoformat``):
  psycopg's list adaptation quotes element by element in Python, as slow as the per-row
  parameters.
- SQLite: ``executemany`` of one prepared statement (in-process, no round trips); one row, ``execute``.

Columns whose value is the same for every row (the building, the batch's ``now``)
are passed once as ``constants`` rather than repeated per row. Values must already
be what the column type accepts (aware datetimes for UTCDateTime, floats for Double).
"""

from __future__ import annotations

import struct
from collections.abc import Mapping, Sequence
from datetime import UTC, datetime, timedelta
from typing import Any

import numpy as np
from sqlalchemy import Table
from sqlalchemy.engine import Connection, Dialect
from sqlalchemy.orm import Session

from service.storage import driver


def insert_rows(
    session: Session | Connection,
    table: Table,
    columns: Sequence[str],
    rows: Sequence[Sequence[Any]],
    *,
    constants: Mapping[str, Any] | None = None,
) -> None:
    """INSERT ``rows`` (tuples in ``columns`` order, plus ``constants`` for every row) in one driver call.

    ``session``: the session (its connection) or the connection of the transaction to write in.
    """
    if not rows:
        return
    constants = dict(constants or {})
    conn = _connection(session)
    dialect = conn.dialect
    q = dialect.identifier_preparer.quote
    target = dialect.identifier_preparer.format_table(table)
    names = ", ".join(q(c) for c in (*columns, *constants))
    if dialect.name == "postgresql":
        select_list = ", ".join(
            [f"v.{q(c)}" for c in columns] + [f"%s::{_pg_type(dialect, table, c)}" for c in constants]
        )
        sql = (
            f"INSERT INTO {target} ({names}) SELECT {select_list} "
            f"FROM unnest({_pg_arrays(dialect, table, columns)}) AS v({', '.join(q(c) for c in columns)})"
        )
        # Positional parameters in text order: the constants of the select list, then the arrays.
        driver.execute(conn, sql, (*constants.values(), *_pg_literals(rows, len(columns), _binary(conn))))
        return
    placeholders = ", ".join(_mark(dialect) for _ in (*columns, *constants))
    params = _sqlite_params(dialect, table, columns, rows, constants)
    _execute_sqlite(conn, f"INSERT INTO {target} ({names}) VALUES ({placeholders})", params)


def update_rows(
    session: Session | Connection,
    table: Table,
    key_columns: Sequence[str],
    value_columns: Sequence[str],
    rows: Sequence[Sequence[Any]],
    *,
    key_constants: Mapping[str, Any] | None = None,
    value_constants: Mapping[str, Any] | None = None,
) -> None:
    """UPDATE the rows matched by keys; each row is (*keys, *values), constants apply to all rows."""
    if not rows:
        return
    key_constants, value_constants = dict(key_constants or {}), dict(value_constants or {})
    conn = _connection(session)
    dialect = conn.dialect
    q = dialect.identifier_preparer.quote
    target = dialect.identifier_preparer.format_table(table)
    columns = [*key_columns, *value_columns]
    if dialect.name == "postgresql":
        sets = [f"{q(c)} = v.{q(c)}" for c in value_columns]
        sets += [f"{q(c)} = %s::{_pg_type(dialect, table, c)}" for c in value_constants]
        where = [f"t.{q(c)} = v.{q(c)}" for c in key_columns]
        where += [f"t.{q(c)} = %s::{_pg_type(dialect, table, c)}" for c in key_constants]
        sql = (
            f"UPDATE {target} AS t SET {', '.join(sets)} "
            f"FROM unnest({_pg_arrays(dialect, table, columns)}) AS v({', '.join(q(c) for c in columns)}) "
            f"WHERE {' AND '.join(where)}"
        )
        # Positional parameters in text order: SET constants, the arrays, WHERE constants.
        params = (*value_constants.values(), *_pg_literals(rows, len(columns), _binary(conn)),
                  *key_constants.values())
        driver.execute(conn, sql, params)
        return
    mark = _mark(dialect)
    set_sql = ", ".join(f"{q(c)} = {mark}" for c in (*value_columns, *value_constants))
    where_sql = " AND ".join(f"{q(c)} = {mark}" for c in (*key_columns, *key_constants))
    # Statement order: SET values (+ value constants), then WHERE keys (+ key constants).
    n_keys = len(key_columns)
    reordered = [(*row[n_keys:], *row[:n_keys]) for row in rows]
    processed = _sqlite_params(dialect, table, [*value_columns, *key_columns], reordered, {})
    vconst = _processed_constants(dialect, table, value_constants)
    kconst = _processed_constants(dialect, table, key_constants)
    n_values = len(value_columns)
    full = [(*p[:n_values], *vconst, *p[n_values:], *kconst) for p in processed]
    _execute_sqlite(conn, f"UPDATE {target} SET {set_sql} WHERE {where_sql}", full)


def _connection(session: Session | Connection) -> Connection:
    return session if isinstance(session, Connection) else session.connection()


def _execute_sqlite(conn: Connection, sql: str, params: list[tuple[Any, ...]]) -> None:
    # One row (a gateway's reading) as a plain execute, more as executemany of the one prepared statement.
    if len(params) == 1:
        driver.execute(conn, sql, params[0])
    else:
        driver.execute(conn, sql, params, many=True)


def _mark(dialect: Dialect) -> str:
    return "?" if dialect.paramstyle == "qmark" else "%s"


def _pg_type(dialect: Dialect, table: Table, column: str) -> str:
    return str(table.c[column].type.compile(dialect=dialect))


def _pg_arrays(dialect: Dialect, table: Table, columns: Sequence[str]) -> str:
    return ", ".join(f"%s::{_pg_type(dialect, table, c)}[]" for c in columns)


def _pg_literals(rows: Sequence[Sequence[Any]], width: int, binary: bool = False) -> list[Any]:
    if width == 0:
        return []
    return [_pg_array_literal(column, binary) for column in zip(*rows, strict=True)]


def _pg_array_literal(values: Sequence[Any], binary: bool = False) -> Any:
    """Return a Postgres array parameter for a column of values: with ``binary`` (psycopg) a
    :class:`PgBinaryArray` for floats and datetimes, else an array literal (or the list, for the
    driver to adapt)."""
    kinds = {type(v) for v in values}
    if kinds == {float}:
        return PgBinaryArray.float8(values) if binary else "{" + ",".join(map(float.__repr__, values)) + "}"
    if kinds == {datetime}:
        if any(v.tzinfo is None for v in values):
            raise ValueError("naive datetime: the database stores aware UTC times only")
        return PgBinaryArray.timestamptz(values) if binary else "{" + ",".join(map(datetime.isoformat, values)) + "}"
    if kinds == {str}:
        return "{" + ",".join('"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"' for v in values) + "}"
    return list(values)


def _sqlite_params(
    dialect: Dialect,
    table: Table,
    columns: Sequence[str],
    rows: Sequence[Sequence[Any]],
    constants: Mapping[str, Any],
) -> list[tuple[Any, ...]]:
    processors = [table.c[c].type._cached_bind_processor(dialect) for c in columns]
    const = _processed_constants(dialect, table, constants)
    if any(processors):
        converted = [
            column if proc is None else tuple(map(proc, column))
            for proc, column in zip(processors, zip(*rows, strict=True), strict=True)
        ]
        rows = list(zip(*converted, strict=True))
    return [(*row, *const) for row in rows] if const else [tuple(row) for row in rows]


def _processed_constants(dialect: Dialect, table: Table, constants: Mapping[str, Any]) -> tuple[Any, ...]:
    out = []
    for name, value in constants.items():
        proc = table.c[name].type._cached_bind_processor(dialect)
        out.append(proc(value) if proc is not None else value)
    return tuple(out)


def _binary(conn: Connection) -> bool:
    """Whether the connection takes :class:`PgBinaryArray` parameters: psycopg (3) with the dumpers,
    which every connection of an engine from ``storage.db.make_engine`` has (:func:`register_psycopg_dumpers`)."""
    if conn.dialect.driver != "psycopg":
        return False
    from psycopg.adapt import PyFormat

    adapters = conn.connection.dbapi_connection.adapters  # type: ignore[union-attr]
    try:
        adapters.get_dumper(_Float8Array, PyFormat.BINARY)
    except Exception:  # a connection made before the registration (another engine's): text literals
        return False
    return True


_PG_EPOCH = datetime(2000, 1, 1, tzinfo=UTC)
_MICROSECOND = timedelta(microseconds=1)
_FLOAT8_OID, _TIMESTAMPTZ_OID = 701, 1184
_ELEMENTS = {_FLOAT8_OID: np.dtype([("length", ">i4"), ("value", ">f8")]),
             _TIMESTAMPTZ_OID: np.dtype([("length", ">i4"), ("value", ">i8")])}


class PgBinaryArray:
    """A one-dimensional ``float8[]`` or ``timestamptz[]`` without NULLs in Postgres' binary format
    (array_send: ndim, flags, element type, length, lower bound, then each element's length and
    big-endian value; a timestamptz is microseconds since 2000-01-01 UTC), sent by psycopg as a
    binary parameter of that array type."""

    __slots__ = ("data",)

    def __init__(self, element_oid: int, values: np.ndarray) -> None:
        elements = np.empty(len(values), dtype=_ELEMENTS[element_oid])
        elements["length"] = 8
        elements["value"] = values
        self.data = struct.pack(">iiIii", 1, 0, element_oid, len(values), 1) + elements.tobytes()

    @classmethod
    def float8(cls, values: Sequence[float]) -> PgBinaryArray:
        return _Float8Array(_FLOAT8_OID, np.array(values, dtype=np.float64))

    @classmethod
    def timestamptz(cls, values: Sequence[datetime]) -> PgBinaryArray:
        """Aware datetimes, exactly (integer microseconds, whatever their offset)."""
        return _TimestamptzArray(_TIMESTAMPTZ_OID, np.array([(v - _PG_EPOCH) // _MICROSECOND for v in values],
                                                            dtype=np.int64))


class _Float8Array(PgBinaryArray):
    __slots__ = ()


class _TimestamptzArray(PgBinaryArray):
    __slots__ = ()


_REGISTERED = False


def register_psycopg_dumpers() -> None:
    """Register the dumpers of :class:`PgBinaryArray`'s kinds with psycopg's global adapters, once (a
    connection copies them when it is made: ``storage.db.make_engine`` calls this for a Postgres engine,
    before its first connection; SQLite-only processes never import psycopg)."""
    global _REGISTERED
    if _REGISTERED:
        return
    import psycopg
    from psycopg.adapt import Dumper
    from psycopg.pq import Format

    def dumper(oid: int) -> type[Dumper]:
        class _ArrayDumper(Dumper):
            format = Format.BINARY

            def dump(self, obj: PgBinaryArray) -> bytes:
                return obj.data

        _ArrayDumper.oid = oid
        return _ArrayDumper

    psycopg.adapters.register_dumper(_Float8Array, dumper(1022))  # float8[]
    psycopg.adapters.register_dumper(_TimestamptzArray, dumper(1185))  # timestamptz[]
    _REGISTERED = True
