"""Buildings: comfort band, HVAC limits, peak window; the gateway token appears only at creation."""

from __future__ import annotations

from datetime import datetime, time
from typing import Annotated, Any

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    StringConstraints,
    field_serializer,
    field_validator,
    model_validator,
)

from service.domain import buildings as domain
from service.storage.models import Building

Celsius = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=-10, le=50)]
Airflow = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=0, le=10)]


class ComfortSettings(BaseModel):
    """Allowed zone air temperature band, degC, when occupied and when unoccupied."""

    model_config = ConfigDict(extra="forbid")

    occupied_lower_c: Celsius = 18.0
    occupied_upper_c: Celsius = 24.0
    unoccupied_lower_c: Celsius = 18.0
    unoccupied_upper_c: Celsius = 32.0

    @model_validator(mode="after")
    def _ordered(self) -> ComfortSettings:
        if self.occupied_lower_c >= self.occupied_upper_c:
            raise ValueError("occupied_lower_c must be below occupied_upper_c")
        if self.unoccupied_lower_c >= self.unoccupied_upper_c:
            raise ValueError("unoccupied_lower_c must be below unoccupied_upper_c")
        return self


class HvacSettings(BaseModel):
    """Supply air temperature, degC, and the supply airflow range, m3/s."""

    model_config = ConfigDict(extra="forbid")

    supply_air_temp_c: Celsius = 13.0
    airflow_min_m3s: Airflow = 0.0
    airflow_max_m3s: Airflow = 0.16

    @model_validator(mode="after")
    def _ordered(self) -> HvacSettings:
        if self.airflow_min_m3s >= self.airflow_max_m3s:
            raise ValueError("airflow_min_m3s must be below airflow_max_m3s")
        return self


class PeakWindowSettings(BaseModel):
    """Daily high-price window, local time "HH:MM" in the building's zone; must not wrap midnight."""

    model_config = ConfigDict(extra="forbid")

    start: time = Field(default=time(15, 0), examples=["15:00"])
    end: time = Field(default=time(18, 0), examples=["18:00"])

    @field_validator("start", "end")
    @classmethod
    def _whole_minutes(cls, value: time) -> time:
        if value.second or value.microsecond or value.tzinfo is not None:
            raise ValueError('must be a local "HH:MM" time without seconds or offset')
        return value

    @model_validator(mode="after")
    def _ordered(self) -> PeakWindowSettings:
        if self.start >= self.end:
            raise ValueError("start must be before end (the window cannot wrap midnight)")
        return self

    @field_serializer("start", "end")
    def _hhmm(self, value: time) -> str:
        return value.strftime("%H:%M")


class BuildingBase(BaseModel):
    """What identifies a building to people and places it in time."""

    name: Annotated[str, StringConstraints(strip_whitespace=True, min_length=1, max_length=200)] = Field(
        examples=["Denver test house"]
    )
    timezone: str = Field(description="IANA time zone name", examples=["America/Denver", "Etc/GMT+7"])

    @field_validator("timezone")
    @classmethod
    def _known_zone(cls, value: str) -> str:
        return domain.validate_timezone(value)


class BuildingCreate(BuildingBase):
    """A new building; every settings block is optional and defaults to the testbed's values."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {
                    "name": "Denver test house",
                    "timezone": "Etc/GMT+7",
                    "comfort": {"occupied_upper_c": 24, "unoccupied_upper_c": 32, "occupied_lower_c": 18},
                    "hvac": {"supply_air_temp_c": 13, "airflow_min_m3s": 0, "airflow_max_m3s": 0.16},
                    "peak": {"start": "15:00", "end": "18:00"},
                }
            ]
        },
    )

    comfort: ComfortSettings = Field(default_factory=ComfortSettings)
    hvac: HvacSettings = Field(default_factory=HvacSettings)
    peak: PeakWindowSettings = Field(default_factory=PeakWindowSettings)

    def comfort_band(self) -> domain.ComfortBand:
        """Return the comfort block as the domain record."""
        return domain.ComfortBand(**self.comfort.model_dump())

    def hvac_limits(self) -> domain.HvacLimits:
        """Return the HVAC block as the domain record."""
        return domain.HvacLimits(**self.hvac.model_dump())

    def peak_window(self) -> domain.PeakWindow:
        """Return the peak block as the domain record."""
        return domain.PeakWindow(start=self.peak.start, end=self.peak.end)


class BuildingPublic(BuildingBase):
    """A building as the API shows it."""

    id: str = Field(examples=["0b6f1c2e-4d7a-4c1e-9a51-3f2d8e7c6b5a"])
    comfort: ComfortSettings
    hvac: HvacSettings
    peak: PeakWindowSettings
    created_at: datetime

    @classmethod
    def from_model(cls, building: Building) -> BuildingPublic:
        """Build the public view of a stored building."""
        return cls(**_public_fields(building))


class BuildingCreated(BuildingPublic):
    """The new building and its gateway token: shown this once, stored only as a hash."""

    gateway_token: str = Field(description="Bearer token for this building's gateway; not retrievable later")

    @classmethod
    def from_model_and_token(cls, building: Building, token: str) -> BuildingCreated:
        """Build the creation response."""
        return cls(**_public_fields(building), gateway_token=token)


class GatewayTokenRotated(BaseModel):
    """A building's new gateway token: shown this once; the previous token no longer works."""

    building_id: str
    gateway_token: str = Field(description="The new bearer token for this building's gateway; not retrievable later")


class BuildingsPublic(BaseModel):
    """The buildings the caller may see (all for the admin, its own for a gateway)."""

    buildings: list[BuildingPublic]


def _public_fields(building: Building) -> dict[str, Any]:
    return {
        "id": building.id,
        "name": building.name,
        "timezone": building.timezone,
        "comfort": ComfortSettings(**domain.comfort_of(building).__dict__),
        "hvac": HvacSettings(**domain.hvac_of(building).__dict__),
        "peak": PeakWindowSettings(start=building.peak_start, end=building.peak_end),
        "created_at": building.created_at,
    }
