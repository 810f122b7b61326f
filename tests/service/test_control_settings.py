"""A building's control settings over HTTP and in the domain: defaults, a change and its audit entry,
every bad value refused with the field named and nothing changed, who may do it."""

from __future__ import annotations

import dataclasses
from typing import Any

import pytest
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from service.domain import buildings, registry
from service.domain.errors import ErrorDetail, InvalidInputError
from service.storage.db import make_sessionmaker
from service.storage.models import ModelAuditEntry

DEFAULTS = {"mode": "mpc", "comfort_weight": 50.0, "peak_price": 3.0, "demand_weight": 0.0, "comfort_margin_c": 0.3}


def _audit(client, building, admin_headers) -> list[dict[str, Any]]:  # type: ignore[no-untyped-def]
    response = client.get(building.url("/audit"), headers=admin_headers)
    assert response.status_code == 200, response.text
    return response.json()["entries"]  # type: ignore[no-any-return]


def _error(field: str | None, reason: str, message: str = "1 invalid field(s); nothing was changed") -> dict[str, Any]:
    return {"error": {"code": "validation_error", "message": message,
                      "details": [{"row": None, "field": field, "reason": reason}]}}


_REQUEST = "1 invalid field(s) in request; nothing was written"  # FastAPI's own validation (types)


def test_the_defaults_are_the_domains_constants() -> None:
    assert dataclasses.asdict(buildings.ControlSettings()) == DEFAULTS
    assert buildings.DEFAULT_COMFORT_WEIGHT == 50.0 and buildings.DEFAULT_PEAK_PRICE == 3.0
    assert buildings.validate_control(buildings.ControlSettings()) == buildings.ControlSettings()


def test_a_new_building_has_the_defaults_everywhere_it_is_shown(client, admin_headers, make_building) -> None:  # type: ignore[no-untyped-def]
    b = make_building()
    assert b.body["control"] == DEFAULTS
    assert client.get(b.url("/control"), headers=admin_headers).json() == DEFAULTS
    assert client.get(b.url(), headers=admin_headers).json()["control"] == DEFAULTS
    assert client.get(b.url(), headers=b.headers).json()["control"] == DEFAULTS  # its gateway sees its own building
    (listed,) = client.get("/v1/buildings", headers=admin_headers).json()["buildings"]
    assert listed["control"] == DEFAULTS


def test_creation_takes_some_settings_and_defaults_the_rest(client, admin_headers, make_building) -> None:  # type: ignore[no-untyped-def]
    b = make_building(control={"mode": "mpc", "peak_price": 4, "demand_weight": 2.5})
    expected = {**DEFAULTS, "mode": "mpc", "peak_price": 4.0, "demand_weight": 2.5}
    assert b.body["control"] == expected
    assert client.get(b.url("/control"), headers=admin_headers).json() == expected
    assert _audit(client, b, admin_headers) == []  # creation is not a change


@pytest.mark.parametrize(
    ("control", "field", "reason", "message"),
    [
        ({"peak_price": 0.5}, "control.peak_price", "must be >= 1 and <= 100", "1 invalid field(s); nothing was changed"),
        ({"mode": "lqr"}, "control.mode", "must be one of policy, mpc", "1 invalid field(s); nothing was changed"),
        ({"comfort_weight": "50"}, "control.comfort_weight", "Input should be a valid number", _REQUEST),
        ({"gain": 1}, "control.gain", "unknown field", _REQUEST),
    ],
)
def test_creation_with_a_bad_setting_creates_nothing(  # type: ignore[no-untyped-def]
    client, admin_headers, control, field, reason, message
) -> None:
    response = client.post("/v1/buildings", json={"name": "x", "timezone": "UTC", "control": control}, headers=admin_headers)
    assert response.status_code == 422
    assert response.json() == _error(field, reason, message)
    assert client.get("/v1/buildings", headers=admin_headers).json()["buildings"] == []


def test_a_valid_put_changes_the_given_fields_and_audits_them(client, admin_headers, make_building) -> None:  # type: ignore[no-untyped-def]
    b = make_building()
    response = client.put(
        b.url("/control"), json={"comfort_weight": 80, "mode": "policy", "reason": "  tenants warm at 17:00 "}, headers=admin_headers
    )
    assert response.status_code == 200, response.text
    changed = {**DEFAULTS, "mode": "policy", "comfort_weight": 80.0}
    assert response.json() == changed
    assert client.get(b.url("/control"), headers=admin_headers).json() == changed
    assert client.get(b.url(), headers=admin_headers).json()["control"] == changed
    (entry,) = _audit(client, b, admin_headers)
    assert {k: v for k, v in entry.items() if k not in ("id", "at")} == {
        "actor": "admin",
        "action": "control_settings",
        "from_version": None,
        "to_version": None,
        "reason": "tenants warm at 17:00",
        "details": {"mode": {"from": "mpc", "to": "policy"}, "comfort_weight": {"from": 50.0, "to": 80.0}},
    }

    # Another change: the fields left out keep the values of the first; the entry names only its own.
    response = client.put(b.url("/control"), json={"peak_price": 5.5, "reason": "new tariff"}, headers=admin_headers)
    assert response.status_code == 200 and response.json() == {**changed, "peak_price": 5.5}
    log = _audit(client, b, admin_headers)
    assert [e["details"] for e in log] == [entry["details"], {"peak_price": {"from": 3.0, "to": 5.5}}]

    # The same values again change nothing and add no entry.
    again = client.put(b.url("/control"), json={"peak_price": 5.5, "mode": "policy", "reason": "again"}, headers=admin_headers)
    assert again.status_code == 200 and again.json() == {**changed, "peak_price": 5.5}
    assert len(_audit(client, b, admin_headers)) == 2


@pytest.mark.parametrize(
    "value",
    [
        {"comfort_weight": 10_000},
        {"comfort_weight": 1e-9},
        {"peak_price": 1},
        {"peak_price": 100},
        {"demand_weight": 0.0},
        {"demand_weight": 10_000},
        {"comfort_margin_c": 0},
        {"comfort_margin_c": 2},
    ],
)
def test_the_bounds_are_inclusive_except_the_comfort_weights_zero(client, admin_headers, make_building, value) -> None:  # type: ignore[no-untyped-def]
    b = make_building()
    response = client.put(b.url("/control"), json={**value, "reason": "edge"}, headers=admin_headers)
    assert response.status_code == 200, response.text
    assert response.json() == {**DEFAULTS, **{k: float(v) for k, v in value.items()}}


BAD = [
    # (body fields, expected error body): the domain's range checks, then FastAPI's type checks
    ({"comfort_weight": 0}, _error("comfort_weight", "must be > 0 and <= 10000")),
    ({"comfort_weight": -5}, _error("comfort_weight", "must be > 0 and <= 10000")),
    ({"comfort_weight": 10_000.5}, _error("comfort_weight", "must be > 0 and <= 10000")),
    ({"peak_price": 0.99}, _error("peak_price", "must be >= 1 and <= 100")),
    ({"peak_price": 101}, _error("peak_price", "must be >= 1 and <= 100")),
    ({"demand_weight": -0.01}, _error("demand_weight", "must be >= 0 and <= 10000")),
    ({"demand_weight": 1e6}, _error("demand_weight", "must be >= 0 and <= 10000")),
    ({"comfort_margin_c": -0.1}, _error("comfort_margin_c", "must be >= 0 and <= 2")),
    ({"comfort_margin_c": 2.5}, _error("comfort_margin_c", "must be >= 0 and <= 2")),
    ({"mode": "lqr"}, _error("mode", "must be one of policy, mpc")),
    ({"mode": None}, _error("mode", "must be one of policy, mpc")),
    ({"comfort_weight": None}, _error("comfort_weight", "must be a number")),
    ({"reason": "   "}, _error("reason", "must not be empty")),
    ({"comfort_weight": "80"}, _error("comfort_weight", "Input should be a valid number", _REQUEST)),
    ({"peak_price": True}, _error("peak_price", "Input should be a valid number", _REQUEST)),
    ({"mode": 1}, _error("mode", "Input should be a valid string", _REQUEST)),
    ({"gain": 2}, _error("gain", "unknown field", _REQUEST)),
]


@pytest.mark.parametrize(("fields", "expected"), BAD)
def test_a_bad_value_answers_422_naming_the_field_and_changes_nothing(  # type: ignore[no-untyped-def]
    client, admin_headers, make_building, fields, expected
) -> None:
    b = make_building(control={"peak_price": 4})
    before = client.get(b.url("/control"), headers=admin_headers).json()
    # A good value beside the bad one is not applied either: all or nothing.
    good = {"demand_weight": 7.0} if "demand_weight" not in fields else {"comfort_margin_c": 1.0}
    response = client.put(b.url("/control"), json={**good, "reason": "try", **fields}, headers=admin_headers)
    assert response.status_code == 422
    assert response.json() == expected
    assert client.get(b.url("/control"), headers=admin_headers).json() == before
    assert _audit(client, b, admin_headers) == []


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity"])
def test_a_non_finite_number_is_refused(client, admin_headers, make_building, literal) -> None:  # type: ignore[no-untyped-def]
    # Python's JSON decoder reads these literals, so they reach validation.
    b = make_building()
    response = client.put(
        b.url("/control"),
        content=f'{{"comfort_weight": {literal}, "reason": "x"}}',
        headers={**admin_headers, "Content-Type": "application/json"},
    )
    assert response.status_code == 422
    assert response.json() == _error("comfort_weight", "Input should be a finite number", _REQUEST)
    assert client.get(b.url("/control"), headers=admin_headers).json() == DEFAULTS


def test_every_bad_field_is_named_at_once(client, admin_headers, make_building) -> None:  # type: ignore[no-untyped-def]
    b = make_building()
    response = client.put(
        b.url("/control"), json={"mode": "x", "peak_price": 0, "comfort_margin_c": 3, "reason": ""}, headers=admin_headers
    )
    assert response.status_code == 422
    assert [(d["field"], d["reason"]) for d in response.json()["error"]["details"]] == [
        ("mode", "must be one of policy, mpc"),
        ("peak_price", "must be >= 1 and <= 100"),
        ("comfort_margin_c", "must be >= 0 and <= 2"),
        ("reason", "must not be empty"),
    ]
    assert response.json()["error"]["message"] == "4 invalid field(s); nothing was changed"


def test_the_reason_is_required(client, admin_headers, make_building) -> None:  # type: ignore[no-untyped-def]
    b = make_building()
    response = client.put(b.url("/control"), json={"peak_price": 4}, headers=admin_headers)
    assert response.status_code == 422
    assert response.json() == _error("reason", "field required", _REQUEST)


def test_only_the_admin_reads_or_changes_them(client, admin_headers, make_building) -> None:  # type: ignore[no-untyped-def]
    b, other = make_building("a"), make_building("b")
    body = {"peak_price": 4, "reason": "gateway try"}
    for headers in (b.headers, other.headers):
        for response in (client.get(b.url("/control"), headers=headers), client.put(b.url("/control"), json=body, headers=headers)):
            assert response.status_code == 403
            assert response.json()["error"]["code"] == "forbidden"
    # Even a bad body from a gateway is a 403, not a 422 that would describe the rules to it.
    assert client.put(b.url("/control"), json={"peak_price": "x"}, headers=b.headers).status_code == 403
    no_token = client.put(b.url("/control"), json=body)
    assert no_token.status_code == 401 and no_token.json()["error"]["code"] == "unauthorized"
    assert client.get(b.url("/control"), headers=admin_headers).json() == DEFAULTS
    assert _audit(client, b, admin_headers) == []


def test_an_unknown_building_is_404(client, admin_headers) -> None:  # type: ignore[no-untyped-def]
    url = "/v1/buildings/00000000-0000-4000-8000-000000000000/control"
    for response in (client.get(url, headers=admin_headers), client.put(url, json={"peak_price": 4, "reason": "r"}, headers=admin_headers)):
        assert response.status_code == 404
        assert response.json() == {"error": {"code": "not_found", "details": [],
                                             "message": "building '00000000-0000-4000-8000-000000000000' not found"}}


# --- the domain, as the decision code and the demo call it ----------------------------------------------


def test_control_of_reads_the_orm_object_and_the_decisions_plain_row(session: Session) -> None:
    b, token = buildings.create(
        session, name="x", timezone="UTC", control=buildings.ControlSettings(mode="mpc", demand_weight=3)
    )
    expected = buildings.ControlSettings(mode="mpc", demand_weight=3.0)
    assert buildings.control_of(b) == expected
    row = buildings.get_by_gateway_token(session, token=token, plain=True)
    assert row is not None and buildings.control_of(row) == expected
    assert isinstance(buildings.control_of(row).demand_weight, float)


def test_update_control_is_all_or_nothing_and_audited(session: Session) -> None:
    b, _ = buildings.create(session, name="x", timezone="UTC")
    with pytest.raises(InvalidInputError) as info:
        buildings.update_control(
            session, building_id=b.id, changes={"peak_price": 2, "comfort_weight": float("nan")}, actor="admin", reason="r"
        )
    assert info.value.details == [ErrorDetail(field="comfort_weight", reason="must be a finite number")]
    session.expire_all()
    assert buildings.control_of(buildings.get(session, building_id=b.id)) == buildings.ControlSettings()

    now = buildings.update_control(session, building_id=b.id, changes={"peak_price": 2}, actor="admin", reason="r")
    assert now == buildings.ControlSettings(peak_price=2.0)
    session.expire_all()
    assert buildings.control_of(buildings.get(session, building_id=b.id)) == now
    (entry,) = registry.get_audit(session, building_id=b.id)
    assert (entry.action, entry.actor, entry.details) == ("control_settings", "admin", {"peak_price": {"from": 3.0, "to": 2.0}})
    count = session.scalar(select(func.count()).select_from(ModelAuditEntry))
    assert count == 1


def test_the_from_values_are_the_ones_replaced_even_after_an_earlier_read(session: Session, engine) -> None:  # type: ignore[no-untyped-def]
    # The route's session has read the building (authorisation) before another request changed it.
    b, _ = buildings.create(session, name="x", timezone="UTC")
    assert buildings.control_of(buildings.get(session, building_id=b.id)).peak_price == 3.0
    with make_sessionmaker(engine)() as other:
        buildings.update_control(other, building_id=b.id, changes={"peak_price": 4}, actor="admin", reason="first")
    buildings.update_control(session, building_id=b.id, changes={"peak_price": 5}, actor="admin", reason="second")
    assert [e.details for e in registry.get_audit(session, building_id=b.id)] == [
        {"peak_price": {"from": 3.0, "to": 4.0}},
        {"peak_price": {"from": 4.0, "to": 5.0}},
    ]


def test_settings_entries_do_not_move_the_rollback_stack() -> None:
    @dataclasses.dataclass
    class E:
        action: str
        from_version: int | None
        to_version: int | None

    log = [E("promote", None, 1), E("control_settings", None, None), E("promote", 1, 2), E("control_settings", None, None)]
    assert registry.rollback_stack(log) == [1]
    assert registry.rollback_target(log) == 1
