"""Buildings: creation (with its gateway token), lookup, and the settings later issues read.

A building's comfort band, HVAC limits, peak window and control settings are stored flat on
the ``buildings`` row; :func:`comfort_of`, :func:`hvac_of`, :func:`peak_of` and
:func:`control_of` give them back as small frozen records for the decision and training code.
The control settings (the operator's trade-off between comfort, energy and peak load) are
changed by :func:`update_control`, validated and audited like a promotion.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import uuid
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from datetime import time
from typing import Any
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

from sqlalchemy import Connection, bindparam, literal_column, select
from sqlalchemy.orm import Session

from service.domain import registry
from service.domain.errors import ErrorDetail, InvalidInputError, NotFoundError
from service.domain.security import hash_token, new_gateway_token, tokens_equal
from service.storage.db import begin_write
from service.storage.driver import DriverStatement
from service.storage.models import Building

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class ComfortBand:
    """Allowed zone air temperature, degC, when occupied and when not (testbed: 24 / 32 upper)."""

    occupied_lower_c: float = 18.0
    occupied_upper_c: float = 24.0
    unoccupied_lower_c: float = 18.0
    unoccupied_upper_c: float = 32.0


@dataclass(frozen=True)
class HvacLimits:
    """What the air system can do: supply air temperature, degC, and the supply airflow range, m3/s."""

    supply_air_temp_c: float = 13.0
    airflow_min_m3s: float = 0.0
    airflow_max_m3s: float = 0.16


@dataclass(frozen=True)
class PeakWindow:
    """Daily high-price window, local wall-clock time in the building's zone, ``start < end``."""

    start: time = time(15, 0)
    end: time = time(18, 0)


# --- control settings (the operator's trade-off) ---------------------------------------------------

CONTROL_MODES = ("policy", "mpc")  # the control-law network, or the exact MPC on the champion model

# The defaults, in one place, to be changed from evidence (the closed-loop Pareto figure of
# comfort against energy and peak load). A change here applies to buildings created afterwards;
# a stored building keeps its values (migration 0006 filled the rows that existed before it).
DEFAULT_CONTROL_MODE = "mpc"
DEFAULT_COMFORT_WEIGHT = 50.0  # energy-cost units per degC*h of planned violation above the band
DEFAULT_PEAK_PRICE = 3.0  # relative energy price inside the peak window (1 outside)
DEFAULT_DEMAND_WEIGHT = 0.0  # energy-cost units per kW of the highest planned peak-window cooling
DEFAULT_COMFORT_MARGIN_C = 0.3  # degC below the band's upper bound the plan aims for


@dataclass(frozen=True)
class Bound:
    """An inclusive range of a numeric setting; ``low_open``: the value must be strictly above ``low``."""

    low: float
    high: float
    low_open: bool = False

    def text(self) -> str:
        """Return the range as the error messages and the API docs state it."""
        return f"{'>' if self.low_open else '>='} {self.low:g} and <= {self.high:g}"

    def contains(self, value: float) -> bool:
        """Tell whether a finite ``value`` lies in the range."""
        above = value > self.low if self.low_open else value >= self.low
        return above and value <= self.high


# The valid range of each numeric control setting (every value must also be finite).
CONTROL_BOUNDS: dict[str, Bound] = {
    "comfort_weight": Bound(0.0, 10_000.0, low_open=True),
    "peak_price": Bound(1.0, 100.0),
    "demand_weight": Bound(0.0, 10_000.0),
    "comfort_margin_c": Bound(0.0, 2.0),
}


@dataclass(frozen=True)
class ControlSettings:
    """How the controller trades comfort against energy and peak load (the MPC's prices).

    Costs are in energy-cost units: relative price x kWh of electric energy, the price being 1
    outside the peak window and ``peak_price`` inside it. Ranges: :data:`CONTROL_BOUNDS`.
    """

    mode: str = DEFAULT_CONTROL_MODE  # CONTROL_MODES: "policy" (control-law network) | "mpc"
    comfort_weight: float = DEFAULT_COMFORT_WEIGHT  # cost per degC*h of planned violation above the band
    peak_price: float = DEFAULT_PEAK_PRICE  # relative energy price inside the peak window
    demand_weight: float = DEFAULT_DEMAND_WEIGHT  # cost per kW of the highest planned peak-window cooling
    comfort_margin_c: float = DEFAULT_COMFORT_MARGIN_C  # degC below the upper bound the plan aims for


CONTROL_FIELDS = tuple(f.name for f in dataclasses.fields(ControlSettings))


def control_problems(values: Mapping[str, Any], *, field_prefix: str = "") -> list[ErrorDetail]:
    """Return what is wrong with these control settings (any subset of the fields), one detail per field."""
    problems = []
    for name, value in values.items():
        field = f"{field_prefix}{name}"
        if name not in CONTROL_FIELDS:
            problems.append(ErrorDetail(field=field, reason="unknown field"))
        elif name == "mode":
            if value not in CONTROL_MODES:
                problems.append(ErrorDetail(field=field, reason=f"must be one of {', '.join(CONTROL_MODES)}"))
        elif isinstance(value, bool) or not isinstance(value, int | float):
            problems.append(ErrorDetail(field=field, reason="must be a number"))
        elif not math.isfinite(value):
            problems.append(ErrorDetail(field=field, reason="must be a finite number"))
        elif not CONTROL_BOUNDS[name].contains(value):
            problems.append(ErrorDetail(field=field, reason=f"must be {CONTROL_BOUNDS[name].text()}"))
    return problems


def validate_control(settings: ControlSettings, *, field_prefix: str = "") -> ControlSettings:
    """Return ``settings`` if every field is valid, else raise InvalidInputError naming each bad field."""
    problems = control_problems(dataclasses.asdict(settings), field_prefix=field_prefix)
    if problems:
        raise InvalidInputError(f"{len(problems)} invalid field(s); nothing was changed", problems)
    return settings


def validate_timezone(name: str) -> str:
    """Return ``name`` if it is an IANA time zone zoneinfo knows, else raise ValueError."""
    try:
        ZoneInfo(name)
    except (ZoneInfoNotFoundError, ValueError, OSError) as exc:
        raise ValueError(f"unknown IANA time zone {name!r}") from exc
    return name


def create(
    session: Session,
    *,
    name: str,
    timezone: str,
    comfort: ComfortBand | None = None,
    hvac: HvacLimits | None = None,
    peak: PeakWindow | None = None,
    control: ControlSettings | None = None,
) -> tuple[Building, str]:
    """Create a building; return it and its gateway token (shown once, stored only as a hash)."""
    comfort, hvac, peak = comfort or ComfortBand(), hvac or HvacLimits(), peak or PeakWindow()
    control = validate_control(control or ControlSettings(), field_prefix="control.")
    control = dataclasses.replace(control, **{k: float(getattr(control, k)) for k in CONTROL_BOUNDS})
    try:
        validate_timezone(timezone)
    except ValueError as exc:
        raise InvalidInputError(str(exc), [ErrorDetail(field="timezone", reason=str(exc))]) from exc
    token = new_gateway_token()
    building = Building(
        id=str(uuid.uuid4()),
        name=name,
        timezone=timezone,
        comfort_occupied_lower_c=comfort.occupied_lower_c,
        comfort_occupied_upper_c=comfort.occupied_upper_c,
        comfort_unoccupied_lower_c=comfort.unoccupied_lower_c,
        comfort_unoccupied_upper_c=comfort.unoccupied_upper_c,
        hvac_supply_air_temp_c=hvac.supply_air_temp_c,
        hvac_airflow_min_m3s=hvac.airflow_min_m3s,
        hvac_airflow_max_m3s=hvac.airflow_max_m3s,
        peak_start=peak.start,
        peak_end=peak.end,
        control_mode=control.mode,
        control_comfort_weight=control.comfort_weight,
        control_peak_price=control.peak_price,
        control_demand_weight=control.demand_weight,
        control_comfort_margin_c=control.comfort_margin_c,
        gateway_token_hash=hash_token(token),
    )
    begin_write(session)  # the caller's session may hold a read transaction (a deferred one cannot wait to write)
    session.add(building)
    session.commit()
    return building, token


def rotate_gateway_token(session: Session, *, building_id: str) -> str:
    """Give the building a new gateway token and return it (shown once, stored only as a hash).

    The old token is refused from the next request on: tokens are looked up per request, nothing
    caches them. There is no overlap period: update the gateway right after.
    """
    # A write transaction first: on SQLite a read transaction (the request's authorisation) that then
    # writes fails at once with "database is locked" when another writer (the decision recorder) committed
    # in between; BEGIN IMMEDIATE waits for the lock instead (the busy timeout).
    begin_write(session)
    building = get(session, building_id=building_id)
    token = new_gateway_token()
    building.gateway_token_hash = hash_token(token)
    session.commit()
    return token


def get(session: Session, *, building_id: str) -> Building:
    """Return the building, or raise NotFoundError."""
    building = session.get(Building, building_id)
    if building is None:
        raise NotFoundError(f"building {building_id!r} not found")
    return building


def get_all(session: Session, *, limit: int = 100, offset: int = 0) -> Sequence[Building]:
    """Return buildings in creation order."""
    stmt = select(Building).order_by(Building.created_at, Building.id).limit(limit).offset(offset)
    return session.scalars(stmt).all()


# Built once with a bound parameter: every gateway request runs it, and building the statement per
# request is SQLAlchemy construction on the hot path.
_BY_TOKEN_HASH = select(Building).where(Building.gateway_token_hash == bindparam("token_hash"))
_ROW_BY_TOKEN_HASH = select(*Building.__table__.c).where(Building.gateway_token_hash == bindparam("token_hash"))


def get_by_gateway_token(session: Session, *, token: str, plain: bool = False) -> Building | None:
    """Return the building whose gateway token this is, or None (one indexed query, no cache).

    No cache here: a token whose building row changed or went away is refused on the next request,
    not after a TTL (the decision keeps the rows it found, but checks each use in its one read:
    decisions.GatewayBuildings). ``plain``: the building's row (every column, read-only, attribute access
    like a Building) through Core instead of an ORM object, several times cheaper, for the decision's hot
    path, which only reads it.
    """
    token_hash = hash_token(token)
    params = {"token_hash": token_hash}
    building = (
        session.connection().execute(_ROW_BY_TOKEN_HASH, params).first() if plain
        else session.scalars(_BY_TOKEN_HASH, params).first()
    )
    if building is None or not tokens_equal(token_hash, building.gateway_token_hash):
        return None
    return building  # type: ignore[return-value]  # a Row of every Building column when plain


# A row if the gateway token (by its hash) is still the building's: one primary-key row.
_TOKEN_IS_CURRENT = DriverStatement(
    select(literal_column("1")).where(
        Building.id == bindparam("building_id"), Building.gateway_token_hash == bindparam("token_hash")
    )
)


class TokenNotCurrentError(Exception):
    """The gateway token a request was authorised by (from a per-process cache) is no longer the building's."""


def token_is_current(session: Session | Connection, *, building_id: str, token_hash: str) -> bool:
    """Whether ``token_hash`` is still the building's gateway token, read in the session's transaction.

    What lets a write authorised from a cache of tokens (the ingestion routes' fast path) be refused
    once the token is rotated: checked inside the write's own transaction (on SQLite under its write
    lock, so a rotation is either before it, and refused, or after it), one primary-key row.
    """
    connection = session if isinstance(session, Connection) else session.connection()
    return bool(_TOKEN_IS_CURRENT.rows(connection, {"building_id": building_id, "token_hash": token_hash}))


def comfort_of(building: Building) -> ComfortBand:
    """Return the building's comfort band."""
    return ComfortBand(
        occupied_lower_c=building.comfort_occupied_lower_c,
        occupied_upper_c=building.comfort_occupied_upper_c,
        unoccupied_lower_c=building.comfort_unoccupied_lower_c,
        unoccupied_upper_c=building.comfort_unoccupied_upper_c,
    )


def hvac_of(building: Building) -> HvacLimits:
    """Return the building's HVAC limits."""
    return HvacLimits(
        supply_air_temp_c=building.hvac_supply_air_temp_c,
        airflow_min_m3s=building.hvac_airflow_min_m3s,
        airflow_max_m3s=building.hvac_airflow_max_m3s,
    )


def peak_of(building: Building) -> PeakWindow:
    """Return the building's peak window."""
    return PeakWindow(start=building.peak_start, end=building.peak_end)


def control_of(building: Building) -> ControlSettings:
    """Return the building's control settings (from the ORM object or a plain row of every column)."""
    return ControlSettings(
        mode=building.control_mode,
        comfort_weight=building.control_comfort_weight,
        peak_price=building.control_peak_price,
        demand_weight=building.control_demand_weight,
        comfort_margin_c=building.control_comfort_margin_c,
    )


def update_control(
    session: Session, *, building_id: str, changes: Mapping[str, Any], actor: str, reason: str
) -> ControlSettings:
    """Change some of the building's control settings and audit it; return the settings now in force.

    ``changes`` holds only the fields to change; the others keep their value. All or nothing: a bad
    value raises InvalidInputError naming each bad field and nothing is written. The change and its
    audit entry (action ``control_settings``, ``details`` {field: {"from", "to"}} of the fields that
    changed) are one transaction, with the building row locked so the "from" values are the ones
    replaced. A request that changes nothing writes nothing (no audit entry).
    """
    reason = reason.strip()
    problems = control_problems(changes)
    if not reason:
        problems.append(ErrorDetail(field="reason", reason="must not be empty"))
    if problems:
        raise InvalidInputError(f"{len(problems)} invalid field(s); nothing was changed", problems)
    building = registry.lock_building(session, building_id=building_id)
    before = control_of(building)
    after = dataclasses.replace(before, **{k: v if k == "mode" else float(v) for k, v in changes.items()})
    diff = {
        name: {"from": getattr(before, name), "to": getattr(after, name)}
        for name in CONTROL_FIELDS
        if getattr(before, name) != getattr(after, name)
    }
    if not diff:
        session.rollback()
        return before
    for name, change in diff.items():
        setattr(building, f"control_{name}", change["to"])
    registry.audit(
        session,
        building_id=building_id,
        actor=actor,
        action="control_settings",
        from_version=None,
        to_version=None,
        reason=reason,
        details=diff,
    )
    session.commit()
    logger.info("building %s: control settings %s changed by %s", building_id, diff, actor)
    return after
