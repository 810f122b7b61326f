"""Buildings: creation (with its gateway token), lookup, and the settings later issues read.

A building's comfort band, HVAC limits and peak window are stored flat on the
``buildings`` row; :func:`comfort_of`, :func:`hvac_of` and :func:`peak_of` give them
back as small frozen records for the decision and training code.
"""

from __future__ import annotations

import uuid
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import time
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

from sqlalchemy import bindparam, select
from sqlalchemy.orm import Session

from service.domain.errors import ErrorDetail, InvalidInputError, NotFoundError
from service.domain.security import hash_token, new_gateway_token, tokens_equal
from service.storage.models import Building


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
) -> tuple[Building, str]:
    """Create a building; return it and its gateway token (shown once, stored only as a hash)."""
    comfort, hvac, peak = comfort or ComfortBand(), hvac or HvacLimits(), peak or PeakWindow()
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
        gateway_token_hash=hash_token(token),
    )
    session.add(building)
    session.commit()
    return building, token


def rotate_gateway_token(session: Session, *, building_id: str) -> str:
    """Give the building a new gateway token and return it (shown once, stored only as a hash).

    The old token is refused from the next request on: tokens are looked up per request, nothing
    caches them. There is no overlap period: update the gateway right after.
    """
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


# Built once with a bound parameter: every gateway request runs it (building the statement per
# request was ~0.05 ms of SQLAlchemy construction).
_BY_TOKEN_HASH = select(Building).where(Building.gateway_token_hash == bindparam("token_hash"))
_ROW_BY_TOKEN_HASH = select(*Building.__table__.c).where(Building.gateway_token_hash == bindparam("token_hash"))


def get_by_gateway_token(session: Session, *, token: str, plain: bool = False) -> Building | None:
    """Return the building whose gateway token this is, or None (one indexed query, no cache).

    No cache here: a token whose building row changed or went away is refused on the next request,
    not after a TTL (the decision keeps the rows it found, but checks each use in its one read:
    decisions.GatewayBuildings). ``plain``: the building's row (every column, read-only, attribute access
    like a Building) through Core instead of an ORM object: 39 against 165 us (SQLite, measured),
    for the decision's hot path, which only reads it.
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
