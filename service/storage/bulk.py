"""Bulk writes at driver level, for ingestion paths where SQLAlchemy's per-row work dominates.

Measured (1000-row readings batch, SQLite): ``session.execute(insert(table), dicts)``
spent ~26 of 31 ms building and processing per-row parameters, the driver 2.5 ms.
These helpers convert each column once with the column type's own bind processor
(so stored values are byte-identical to what the ORM writes and queries compare
against) and hand the driver one statement:

- Postgres: one ``INSERT ... SELECT FROM unnest(<arrays>)`` / ``UPDATE ... FROM unnest(...)``
  (one round trip whatever the row count). The arrays are sent as array literals built
  with ``str.join`` (floats by ``repr``, which round-trips exactly; datetimes by
  ``isoformat``): psycopg's own list adaptation quotes element by element in Python
  and cost ~25 ms per 1000-row batch, the literals well under 1 ms;
- SQLite: ``executemany`` of a prepared statement (in-process, no round trips).

Values must already be what the column type accepts (aware datetimes for UTCDateTime,
floats for Double); the caller validates them.
"""

from __future__ import annotations

from collections.abc import Sequence
from datetime import datetime
from typing import Any

from sqlalchemy import Table
from sqlalchemy.engine import Connection, Dialect
from sqlalchemy.orm import Session


def insert_rows(
    session: Session, table: Table, columns: Sequence[str], rows: Sequence[Sequence[Any]]
) -> None:
    """INSERT ``rows`` (tuples in ``columns`` order) into ``table`` in one driver call."""
    if not rows:
        return
    conn = session.connection()
    dialect = conn.dialect
    target = dialect.identifier_preparer.format_table(table)
    names = ", ".join(_quote(dialect, c) for c in columns)
    if dialect.name == "postgresql":
        arrays = _pg_arrays(dialect, table, columns)
        conn.exec_driver_sql(
            f"INSERT INTO {target} ({names}) SELECT * FROM unnest({arrays})", _pg_columns(rows)
        )
        return
    placeholders = ", ".join(_placeholder(dialect) for _ in columns)
    _executemany(
        conn,
        f"INSERT INTO {target} ({names}) VALUES ({placeholders})",
        _processed(dialect, table, columns, rows),
    )


def update_rows(
    session: Session,
    table: Table,
    key_columns: Sequence[str],
    value_columns: Sequence[str],
    rows: Sequence[Sequence[Any]],
) -> None:
    """UPDATE ``value_columns`` of the rows matched by ``key_columns``; each row is (*keys, *values)."""
    if not rows:
        return
    conn = session.connection()
    dialect = conn.dialect
    target = dialect.identifier_preparer.format_table(table)
    columns = [*key_columns, *value_columns]
    if dialect.name == "postgresql":
        arrays = _pg_arrays(dialect, table, columns)
        alias = ", ".join(_quote(dialect, c) for c in columns)
        sets = ", ".join(f"{_quote(dialect, c)} = v.{_quote(dialect, c)}" for c in value_columns)
        where = " AND ".join(f"t.{_quote(dialect, c)} = v.{_quote(dialect, c)}" for c in key_columns)
        sql = f"UPDATE {target} AS t SET {sets} FROM unnest({arrays}) AS v({alias}) WHERE {where}"
        conn.exec_driver_sql(sql, _pg_columns(rows))
        return
    mark = _placeholder(dialect)
    sets = ", ".join(f"{_quote(dialect, c)} = {mark}" for c in value_columns)
    where = " AND ".join(f"{_quote(dialect, c)} = {mark}" for c in key_columns)
    # Statement order is SET values, then WHERE keys: reorder each row accordingly.
    n_keys = len(key_columns)
    reordered = [(*row[n_keys:], *row[:n_keys]) for row in _processed(dialect, table, columns, rows)]
    _executemany(conn, f"UPDATE {target} SET {sets} WHERE {where}", reordered)


def _quote(dialect: Dialect, name: str) -> str:
    return dialect.identifier_preparer.quote(name)


def _placeholder(dialect: Dialect) -> str:
    return "?" if dialect.paramstyle == "qmark" else "%s"


def _pg_arrays(dialect: Dialect, table: Table, columns: Sequence[str]) -> str:
    return ", ".join(f"%s::{table.c[c].type.compile(dialect=dialect)}[]" for c in columns)


def _pg_columns(rows: Sequence[Sequence[Any]]) -> tuple[str | list[Any], ...]:
    return tuple(_pg_array_literal(column) for column in zip(*rows, strict=True))


def _pg_array_literal(values: Sequence[Any]) -> str | list[Any]:
    """Return a Postgres array literal for a column of values (or the list, for psycopg to adapt)."""
    kinds = {type(v) for v in values}
    if kinds == {float}:
        return "{" + ",".join(map(float.__repr__, values)) + "}"
    if kinds == {datetime}:
        if any(v.tzinfo is None for v in values):
            raise ValueError("naive datetime: the database stores aware UTC times only")
        return "{" + ",".join(v.isoformat() for v in values) + "}"
    if kinds == {str}:
        return "{" + ",".join('"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"' for v in values) + "}"
    return list(values)


def _processed(
    dialect: Dialect, table: Table, columns: Sequence[str], rows: Sequence[Sequence[Any]]
) -> list[tuple[Any, ...]]:
    processors = [table.c[c].type._cached_bind_processor(dialect) for c in columns]
    if not any(processors):
        return [tuple(row) for row in rows]
    converted = []
    for processor, column in zip(processors, zip(*rows, strict=True), strict=True):
        if processor is None:
            converted.append(column)
        else:
            cache: dict[Any, Any] = {}  # constant columns (building_id, created_at) convert once
            out = []
            for value in column:
                try:
                    out.append(cache[value])
                except KeyError:
                    out.append(cache.setdefault(value, processor(value)))
                except TypeError:  # unhashable
                    out.append(processor(value))
            converted.append(tuple(out))
    return list(zip(*converted, strict=True))


def _executemany(conn: Connection, sql: str, rows: list[tuple[Any, ...]]) -> None:
    conn.exec_driver_sql(sql, rows)  # type: ignore[arg-type]
