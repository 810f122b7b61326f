"""SQLAlchemy 2 models of the service (typed ``Mapped[]`` columns).

Units are in the column names (``_c`` degC, ``_w`` W, ``_w_m2`` W/m2, ``_m3s`` m3/s);
every time is an aware UTC datetime (:class:`~service.storage.base.UTCDateTime`).
"""

from __future__ import annotations

from datetime import datetime, time

from sqlalchemy import Double, ForeignKey, Integer, String, Time
from sqlalchemy.orm import Mapped, mapped_column

from service.storage.base import Base, UTCDateTime, utcnow


class Building(Base):
    """A building the service learns and controls, with its comfort band, HVAC limits and peak window."""

    __tablename__ = "buildings"

    id: Mapped[str] = mapped_column(String(36), primary_key=True)  # uuid4, canonical text form
    name: Mapped[str] = mapped_column(String(200))
    timezone: Mapped[str] = mapped_column(String(64))  # IANA name, e.g. "America/Denver", "Etc/GMT+7"
    comfort_occupied_lower_c: Mapped[float] = mapped_column(Double)
    comfort_occupied_upper_c: Mapped[float] = mapped_column(Double)
    comfort_unoccupied_lower_c: Mapped[float] = mapped_column(Double)
    comfort_unoccupied_upper_c: Mapped[float] = mapped_column(Double)
    hvac_supply_air_temp_c: Mapped[float] = mapped_column(Double)
    hvac_airflow_min_m3s: Mapped[float] = mapped_column(Double)
    hvac_airflow_max_m3s: Mapped[float] = mapped_column(Double)
    peak_start: Mapped[time] = mapped_column(Time)  # local wall-clock time in the building's zone
    peak_end: Mapped[time] = mapped_column(Time)
    # sha256 hex of the gateway token; the token itself is shown once at creation and never stored.
    gateway_token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class Reading(Base):
    """One 15-minute sensor reading, describing the interval that ENDS at ``ts``.

    ``zone_temp_c`` is the zone air temperature at ``ts``; the other values are the
    interval's means. ``hvac_power_w`` is the thermal power delivered to the zone air
    (+ heating, - cooling). The primary key (building_id, ts) is the uniqueness the
    idempotent upsert relies on.
    """

    __tablename__ = "readings"

    building_id: Mapped[str] = mapped_column(
        String(36), ForeignKey("buildings.id", ondelete="CASCADE"), primary_key=True
    )
    ts: Mapped[datetime] = mapped_column(UTCDateTime, primary_key=True)
    zone_temp_c: Mapped[float] = mapped_column(Double)
    outdoor_temp_c: Mapped[float] = mapped_column(Double)
    solar_w_m2: Mapped[float] = mapped_column(Double)
    occupancy: Mapped[float] = mapped_column(Double)  # 0..1 of the design occupancy
    hvac_power_w: Mapped[float] = mapped_column(Double)
    supply_airflow_m3s: Mapped[float] = mapped_column(Double)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class ForecastPoint(Base):
    """One point of a weather forecast issue; for a given ``ts`` the latest ``issued_at`` wins."""

    __tablename__ = "forecast_points"

    building_id: Mapped[str] = mapped_column(
        String(36), ForeignKey("buildings.id", ondelete="CASCADE"), primary_key=True
    )
    ts: Mapped[datetime] = mapped_column(UTCDateTime, primary_key=True)
    issued_at: Mapped[datetime] = mapped_column(UTCDateTime, primary_key=True)
    outdoor_temp_c: Mapped[float] = mapped_column(Double)
    solar_w_m2: Mapped[float] = mapped_column(Double)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class Decision(Base):
    """A decision served for the 15-minute interval that STARTS at ``ts`` (one row per interval).

    ``source`` is "policy" (the champion's control law, ``model_version`` set) or
    "fallback" (the on-off rule, ``reason`` says why). A repeated request for the
    same interval replaces the row: the stored decision is the last one served.
    """

    __tablename__ = "decisions"

    building_id: Mapped[str] = mapped_column(
        String(36), ForeignKey("buildings.id", ondelete="CASCADE"), primary_key=True
    )
    ts: Mapped[datetime] = mapped_column(UTCDateTime, primary_key=True)
    served_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    source: Mapped[str] = mapped_column(String(16))
    model_version: Mapped[int | None] = mapped_column(Integer, nullable=True)
    supply_airflow_m3s: Mapped[float] = mapped_column(Double)
    setpoint_c: Mapped[float] = mapped_column(Double)
    hvac_power_w: Mapped[float] = mapped_column(Double)
    reason: Mapped[str] = mapped_column(String(500))
