"""The stored record of a decision: one prepared upsert, and on Postgres an asynchronous commit for
that transaction only (decisions.record)."""

from __future__ import annotations

import dataclasses
from datetime import timedelta

from sqlalchemy import text

from service.domain import decisions
from service.domain.decisions import DecisionResult
from tests.conftest import T0

AT = T0 + timedelta(days=1)


def _result(building_id: str, power: float) -> DecisionResult:
    return DecisionResult(building_id=building_id, timestamp=AT, valid_until=AT + decisions.STEP,
                          supply_airflow_m3s=0.1, setpoint_c=24.0, hvac_power_w=power, source="policy",
                          model_version=3, reason="champion v3 control law")


def test_record_upserts_and_keeps_other_transactions_synchronous(make_building, app, backend) -> None:
    b = make_building()
    with app.state.sessionmaker() as session:
        decisions.record(session, decision=_result(b.id, -1000.0))
        decisions.record(session, decision=dataclasses.replace(_result(b.id, -500.0), source="fallback"))
        stored = decisions.get_all(session, building_id=b.id)
        assert [(d.hvac_power_w, d.source) for d in stored] == [(-500.0, "fallback")]
        if backend == "postgres":
            # SET LOCAL ended with the record's transaction: the next one commits synchronously again.
            assert session.execute(text("SHOW synchronous_commit")).scalar() == "on"
            session.rollback()
