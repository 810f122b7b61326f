"""The stored record of a decision: one prepared upsert, and on Postgres an asynchronous commit for
that transaction only (decisions.record_many)."""

from __future__ import annotations

import dataclasses
from datetime import timedelta

from sqlalchemy import event, text

from service.domain import decisions
from service.domain.decisions import DecisionResult
from service.storage.base import utcnow
from tests.conftest import T0

AT = T0 + timedelta(days=1)


def _result(building_id: str, power: float) -> DecisionResult:
    return DecisionResult(building_id=building_id, timestamp=AT, valid_until=AT + decisions.STEP,
                          supply_airflow_m3s=0.1, setpoint_c=24.0, hvac_power_w=power, source="policy",
                          model_version=3, reason="champion v3 control law")


def test_record_upserts_and_keeps_other_transactions_synchronous(make_building, app, backend) -> None:
    b = make_building()
    with app.state.sessionmaker() as session:
        decisions.record_many(session, [(_result(b.id, -1000.0), utcnow())])
        decisions.record_many(session, [(dataclasses.replace(_result(b.id, -500.0), source="fallback"), utcnow())])
        stored = decisions.get_all(session, building_id=b.id)
        assert [(d.hvac_power_w, d.source) for d in stored] == [(-500.0, "fallback")]
        if backend == "postgres":
            # set_config(..., true) ended with the record's transaction: the next one commits synchronously.
            assert session.execute(text("SHOW synchronous_commit")).scalar() == "on"
            session.rollback()


def test_the_postgres_upsert_turns_synchronous_commit_off_for_its_own_transaction(make_building, app, backend) -> None:
    if backend != "postgres":
        return
    b = make_building()
    values = {
        "building_id": b.id, "ts": AT, "served_at": AT, "source": "policy", "model_version": None,
        "supply_airflow_m3s": 0.1, "setpoint_c": 24.0, "hvac_power_w": -100.0, "reason": "x",
    }
    with app.state.sessionmaker() as session:
        assert session.execute(text("SHOW synchronous_commit")).scalar() == "on"
        session.execute(decisions._upsert_statement("postgresql"), values)
        assert session.execute(text("SHOW synchronous_commit")).scalar() == "off"  # this transaction
        session.commit()
        assert session.execute(text("SHOW synchronous_commit")).scalar() == "on"  # the next one
        assert [d.model_version for d in decisions.get_all(session, building_id=b.id)] == [None]


def test_a_decision_session_is_autocommit(make_building, app, backend) -> None:
    """The decision's reads need no BEGIN/COMMIT (both backends), and a statement in its session is its
    own transaction: written and visible to another session without a commit call; the pool connection
    goes back to transactions afterwards."""
    b = make_building()
    seen: list[str] = []

    def listen(conn, cursor, statement, parameters, context, executemany):  # type: ignore[no-untyped-def]
        seen.append(statement)

    engine = app.state.engine
    event.listen(engine, "before_cursor_execute", listen)
    try:
        with app.state.sessionmaker() as session:
            decisions.begin_decision(session)
            session.execute(decisions._upsert_statement(session.get_bind().dialect.name), {
                "building_id": b.id, "ts": AT, "served_at": AT, "source": "fallback", "model_version": None,
                "supply_airflow_m3s": 0.0, "setpoint_c": 24.0, "hvac_power_w": 0.0, "reason": "r",
            })
            with app.state.sessionmaker() as other:  # no commit yet: autocommit wrote it already
                assert [d.source for d in decisions.get_all(other, building_id=b.id)] == ["fallback"]
            session.commit()
    finally:
        event.remove(engine, "before_cursor_execute", listen)
    if backend == "sqlite":  # (psycopg sends its BEGIN without a cursor statement)
        assert seen[0].startswith("INSERT INTO decisions")  # no BEGIN before the decision session's statement
        assert "BEGIN" in seen[1:]  # the other session's
    with app.state.sessionmaker() as session:
        session.execute(text("SELECT 1"))
        assert session.in_transaction()
        raw = session.connection().connection.dbapi_connection
        if backend == "postgres":
            assert raw.autocommit is False
        else:
            assert raw.in_transaction  # BEGIN again
