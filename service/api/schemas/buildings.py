"""Buildings: comfort band, HVAC limits, peak window, control settings; the gateway token appears only at creation."""

from __future__ import annotations

import dataclasses
from datetime import datetime, time
from typing import Annotated, Any
from zoneinfo import available_timezones

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    StringConstraints,
    WithJsonSchema,
    field_serializer,
    field_validator,
    model_validator,
)

from service.api.schemas.common import NOT_BLANK_PATTERN
from service.domain import buildings as domain
from service.storage.models import Building

Celsius = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=-10, le=50)]
Airflow = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=0, le=10)]


class ComfortSettings(BaseModel):
    """Allowed zone air temperature band, degC, when occupied and when unoccupied; each lower bound
    below its upper bound (422 otherwise)."""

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
    """Supply air temperature, degC, and the supply airflow range, m3/s (``airflow_min_m3s`` below
    ``airflow_max_m3s``, 422 otherwise)."""

    model_config = ConfigDict(extra="forbid")

    supply_air_temp_c: Celsius = 13.0
    airflow_min_m3s: Airflow = 0.0
    airflow_max_m3s: Airflow = 0.16

    @model_validator(mode="after")
    def _ordered(self) -> HvacSettings:
        if self.airflow_min_m3s >= self.airflow_max_m3s:
            raise ValueError("airflow_min_m3s must be below airflow_max_m3s")
        return self


# A local wall-clock time as the API reads and writes it: "HH:MM" (validation also takes "HH:MM:00").
# The schema is stated by hand: pydantic's would be RFC 3339 ``format: time``, which requires seconds
# and an offset, and an offset is refused here.
HHMM_PATTERN = "^(?:[01][0-9]|2[0-3]):[0-5][0-9]$"
LocalTime = Annotated[
    time, WithJsonSchema({"type": "string", "pattern": HHMM_PATTERN, "description": 'local time "HH:MM"'})
]


class PeakWindowSettings(BaseModel):
    """Daily high-price window, local time "HH:MM" in the building's zone; ``start`` before ``end``
    (the window must not wrap midnight)."""

    model_config = ConfigDict(extra="forbid")

    start: LocalTime = Field(default=time(15, 0), examples=["15:00"], json_schema_extra={"default": "15:00"})
    end: LocalTime = Field(default=time(18, 0), examples=["18:00"], json_schema_extra={"default": "18:00"})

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


# The control settings' types say "a finite JSON number" (or text for the mode); their ranges are the
# domain's (buildings.CONTROL_BOUNDS), checked by it, so a bad value gets the same 422 over the API
# and from Python callers, and the numbers live in one place.
_CONTROL_MEANING = {
    "comfort_weight": "cost per degC*h of planned comfort violation above the band, in energy-cost units "
    "(relative price x kWh electric)",
    "peak_price": "relative energy price inside the peak window (1 outside)",
    "demand_weight": "cost per kW of the highest planned cooling inside the peak window (a demand charge)",
    "comfort_margin_c": "degC below the comfort band's upper bound that the plan aims for (model and forecast error)",
}
_MODE_DOC = 'how decisions are planned: "policy" (the control-law network) or "mpc" (exact MPC on the champion model)'


def _control_number(name: str, example: float) -> Any:
    bound = domain.CONTROL_BOUNDS[name]
    # The range goes into the schema only (the domain checks it, with its own 422 message).
    limits = {"exclusiveMinimum" if bound.low_open else "minimum": bound.low, "maximum": bound.high}
    return Annotated[
        float,
        Field(
            strict=True,  # no "50" strings or booleans; ints are fine
            allow_inf_nan=False,
            description=f"{_CONTROL_MEANING[name]}; {bound.text()}",
            examples=[example],
            json_schema_extra=limits,
        ),
    ]


ComfortWeight = _control_number("comfort_weight", domain.DEFAULT_COMFORT_WEIGHT)
PeakPrice = _control_number("peak_price", domain.DEFAULT_PEAK_PRICE)
DemandWeight = _control_number("demand_weight", domain.DEFAULT_DEMAND_WEIGHT)
ComfortMargin = _control_number("comfort_margin_c", domain.DEFAULT_COMFORT_MARGIN_C)
Mode = Annotated[
    str,
    Field(
        strict=True,
        description=_MODE_DOC,
        examples=list(domain.CONTROL_MODES),
        json_schema_extra={"enum": list(domain.CONTROL_MODES)},  # checked by the domain
    ),
]


class ControlSettingsPublic(BaseModel):
    """How the controller trades comfort against energy and peak load (the MPC's prices)."""

    mode: Mode
    comfort_weight: ComfortWeight
    peak_price: PeakPrice
    demand_weight: DemandWeight
    comfort_margin_c: ComfortMargin

    @classmethod
    def from_domain(cls, control: domain.ControlSettings) -> ControlSettingsPublic:
        """Build the public view of the domain record."""
        return cls(**dataclasses.asdict(control))


class ControlSettingsCreate(ControlSettingsPublic):
    """A new building's control settings; each field defaults to the service's default."""

    model_config = ConfigDict(extra="forbid")

    mode: Mode = domain.DEFAULT_CONTROL_MODE
    comfort_weight: ComfortWeight = domain.DEFAULT_COMFORT_WEIGHT
    peak_price: PeakPrice = domain.DEFAULT_PEAK_PRICE
    demand_weight: DemandWeight = domain.DEFAULT_DEMAND_WEIGHT
    comfort_margin_c: ComfortMargin = domain.DEFAULT_COMFORT_MARGIN_C


def _control_update_schema(schema: dict[str, Any]) -> None:
    """The example, and each setting as its type without null (the domain refuses a null; None in the
    model only means "left out")."""
    schema["examples"] = [{"comfort_weight": 80, "peak_price": 4, "reason": "tenants complained at 17:00"}]
    for name in domain.CONTROL_FIELDS:
        field = schema["properties"][name]
        field.pop("default", None)
        branches = [b for b in field.pop("anyOf", []) if b.get("type") != "null"]
        if len(branches) == 1:
            field.update({**branches[0], **field})


class ControlUpdate(BaseModel):
    """A change of some control settings and why (goes into the audit log); a field left out keeps its value."""

    model_config = ConfigDict(extra="forbid", json_schema_extra=_control_update_schema)

    # A field given as null is refused by the domain like any bad value; left out, it is kept. (None is
    # only the "left out" default, so the schema does not offer null: _control_update_schema.)
    mode: Mode | None = None
    comfort_weight: ComfortWeight | None = None
    peak_price: PeakPrice | None = None
    demand_weight: DemandWeight | None = None
    comfort_margin_c: ComfortMargin | None = None
    reason: str = Field(
        max_length=2000,
        description="why; required and not blank, goes into the audit log",
        json_schema_extra={"pattern": NOT_BLANK_PATTERN},  # the domain refuses a blank one
    )

    def changes(self) -> dict[str, Any]:
        """Return the settings the request gives (not the reason), by name."""
        return {k: v for k, v in self.model_dump(exclude_unset=True).items() if k != "reason"}


class BuildingBase(BaseModel):
    """What identifies a building to people and places it in time."""

    name: Annotated[str, StringConstraints(strip_whitespace=True, min_length=1, max_length=200)] = Field(
        examples=["Denver test house"],
        description="1 to 200 characters once leading and trailing spaces are stripped",
        json_schema_extra={"pattern": NOT_BLANK_PATTERN},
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
                    "control": {"mode": "policy", "comfort_weight": 50, "peak_price": 3},
                }
            ]
        },
    )

    # The zones this server knows (its tz database), stated as the enum; validated as before.
    timezone: str = Field(
        description="IANA time zone name",
        examples=["America/Denver", "Etc/GMT+7"],
        json_schema_extra={"enum": sorted(available_timezones())},
    )
    comfort: ComfortSettings = Field(default_factory=ComfortSettings)
    hvac: HvacSettings = Field(default_factory=HvacSettings)
    peak: PeakWindowSettings = Field(default_factory=PeakWindowSettings)
    control: ControlSettingsCreate = Field(default_factory=ControlSettingsCreate)

    def comfort_band(self) -> domain.ComfortBand:
        """Return the comfort block as the domain record."""
        return domain.ComfortBand(**self.comfort.model_dump())

    def hvac_limits(self) -> domain.HvacLimits:
        """Return the HVAC block as the domain record."""
        return domain.HvacLimits(**self.hvac.model_dump())

    def peak_window(self) -> domain.PeakWindow:
        """Return the peak block as the domain record."""
        return domain.PeakWindow(start=self.peak.start, end=self.peak.end)

    def control_settings(self) -> domain.ControlSettings:
        """Return the control block as the domain record (validated by the domain)."""
        return domain.ControlSettings(**self.control.model_dump())


class BuildingPublic(BuildingBase):
    """A building as the API shows it."""

    id: str = Field(examples=["0b6f1c2e-4d7a-4c1e-9a51-3f2d8e7c6b5a"])
    comfort: ComfortSettings
    hvac: HvacSettings
    peak: PeakWindowSettings
    control: ControlSettingsPublic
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
        "control": ControlSettingsPublic.from_domain(domain.control_of(building)),
        "created_at": building.created_at,
    }
