"""The gateway's TOML file: which BACnet points make the reading, which take the commands.

    [service]
    url = "http://127.0.0.1:8000"
    credentials = "credentials.json"        # building id + gateway token (modnn-bridge provision)
    # or: building_id = "..." and the token in the environment variable token_env (MODNN_GATEWAY_TOKEN)

    [bacnet]
    address = "127.0.0.2/8:47809"           # the gateway's own BACnet/IP address
    device_instance = 4001                  # the gateway's own device object

    [clock]
    source = "wall"                         # the building's 15-minute grid; "device": a simulated clock
    timezone = "Etc/GMT+7"

    [devices.ahu]
    address = "127.0.0.1:47808"

    [readings.zone_temp_c]
    device = "ahu"
    object = "analog-input,1"
    units = "degrees-celsius"               # the point's units; the gateway converts to the service's

    [commands]
    priority = 10                           # the gateway's slot in the priority arrays (1-16)
    [commands.supply_airflow_m3s]
    device = "ahu"
    object = "analog-output,1"
    units = "cubic-meters-per-second"

Relative paths (credentials, spool, record) are relative to the TOML file. docs/bacnet.md has the
whole reference; `load` raises ConfigError with the file, the key and what is wrong.
"""

from __future__ import annotations

import math
import os
import re
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

READING_FIELDS = (
    "zone_temp_c", "outdoor_temp_c", "solar_w_m2", "occupancy", "hvac_power_w", "supply_airflow_m3s",
)
COMMAND_FIELDS = ("supply_airflow_m3s", "setpoint_c")
# The service's accepted ranges (its readings schema answers 422 outside them); a point's own
# min/max narrows them to what is plausible at the site.
SERVICE_RANGES: dict[str, tuple[float, float]] = {
    "zone_temp_c": (-30.0, 60.0),
    "outdoor_temp_c": (-60.0, 60.0),
    "solar_w_m2": (0.0, 1500.0),
    "occupancy": (0.0, 1.0),
    "hvac_power_w": (-100_000.0, 100_000.0),
    "supply_airflow_m3s": (0.0, 10.0),
    "setpoint_c": (10.0, 40.0),
}
# What each field measures; a point's units must be of the same quantity.
QUANTITY = {
    "zone_temp_c": "temperature", "outdoor_temp_c": "temperature", "setpoint_c": "temperature",
    "solar_w_m2": "irradiance", "occupancy": "fraction", "hvac_power_w": "power",
    "supply_airflow_m3s": "airflow",
}
# BACnet engineering units (bacpypes3's names) -> (quantity, to the service's unit, back from it).
UNITS: dict[str, tuple[str, Callable[[float], float], Callable[[float], float]]] = {
    "degrees-celsius": ("temperature", lambda v: v, lambda v: v),
    "degrees-fahrenheit": ("temperature", lambda v: (v - 32.0) * 5.0 / 9.0, lambda v: v * 9.0 / 5.0 + 32.0),
    "degrees-kelvin": ("temperature", lambda v: v - 273.15, lambda v: v + 273.15),
    "watts-per-square-meter": ("irradiance", lambda v: v, lambda v: v),
    "no-units": ("fraction", lambda v: v, lambda v: v),
    "percent": ("fraction", lambda v: v / 100.0, lambda v: v * 100.0),
    "watts": ("power", lambda v: v, lambda v: v),
    "kilowatts": ("power", lambda v: v * 1e3, lambda v: v / 1e3),
    "btus-per-hour": ("power", lambda v: v * 0.29307107, lambda v: v / 0.29307107),
    "tons-refrigeration": ("power", lambda v: v * 3516.8528, lambda v: v / 3516.8528),
    "cubic-meters-per-second": ("airflow", lambda v: v, lambda v: v),
    "cubic-meters-per-hour": ("airflow", lambda v: v / 3600.0, lambda v: v * 3600.0),
    "liters-per-second": ("airflow", lambda v: v / 1e3, lambda v: v * 1e3),
    "cubic-feet-per-minute": ("airflow", lambda v: v * 0.00047194745, lambda v: v / 0.00047194745),
}
OBJECT_TYPES = {
    "analog-input", "analog-output", "analog-value", "binary-input", "binary-output", "binary-value",
    "multi-state-input", "multi-state-value", "characterstring-value", "large-analog-value",
}
BINARY_TYPES = {"binary-input", "binary-output", "binary-value"}
SAMPLE_MODES = ("last", "mean")
DEFAULT_SAMPLE = {f: ("last" if f == "zone_temp_c" else "mean") for f in READING_FIELDS}  # the schema's meaning
ON_FALLBACK = ("relinquish", "write")
_OBJECT = re.compile(r"^([a-z-]+),(\d+)$")


class ConfigError(ValueError):
    """The TOML file cannot drive a gateway; the message names the file and the key."""


@dataclass(frozen=True)
class Device:
    """A BACnet/IP device, addressed directly (IP:port; a host name is resolved when used)."""

    name: str
    address: str


@dataclass(frozen=True)
class Point:
    """One BACnet property and how its value becomes a number in the service's unit."""

    key: str  # "readings.zone_temp_c", "commands.setpoint_c", "clock.point"
    field: str  # the reading's or command's field ("" for clock points)
    device: Device
    object_type: str
    instance: int
    prop: str = "present-value"  # the BACnet property ("property" in the TOML file)
    units: str | None = None  # the point's units (UNITS); None for binary and text points
    scale: float = 1.0  # applied after the unit conversion (scale = -1: a cooling power the BMS reports positive)
    offset: float = 0.0
    sample: str = "last"  # "last": the value at the interval's end; "mean": the mean of the interval's samples
    low: float = -math.inf  # plausible range in the service's unit; outside it the value is an error
    high: float = math.inf

    @property
    def object_id(self) -> str:
        """bacpypes3's 'type,instance' form."""
        return f"{self.object_type},{self.instance}"

    @property
    def label(self) -> str:
        """Where the point is, for log lines: 'readings.zone_temp_c (ahu analog-input,1 present-value)'."""
        return f"{self.key} ({self.device.name} {self.object_id} {self.prop})"

    def to_service(self, raw: float) -> float:
        """The raw BACnet number in the service's unit."""
        value = UNITS[self.units][1](raw) if self.units else raw
        return value * self.scale + self.offset

    def from_service(self, value: float) -> float:
        """A service value (a command) in the point's own unit."""
        raw = (value - self.offset) / self.scale
        return UNITS[self.units][2](raw) if self.units else raw


@dataclass(frozen=True)
class GatewayConfig:
    """A validated gateway configuration (see the module docstring and docs/bacnet.md)."""

    path: Path
    service_url: str
    building_id: str
    token: str
    timeout_s: float
    batch_size: int
    bacnet_address: str
    device_instance: int
    bacnet_timeout_s: float
    bacnet_retries: int
    clock_source: str  # "wall" | "device"
    timezone: ZoneInfo
    sample_s: float  # wall clock: period of the "mean" samples
    clock_point: Point | None  # device clock: the simulated time (ISO 8601 text)
    ack_point: Point | None  # device clock: the gateway writes the time it handled
    poll_max_s: float  # device clock: the longest wait between two reads of the clock
    wait_for_training: bool  # device clock: hold the simulation while the service trains (testbed)
    training_wait_max_s: float
    devices: dict[str, Device]
    readings: dict[str, Point]
    commands: dict[str, Point]
    priority: int
    on_fallback: str  # "relinquish" | "write"
    spool: Path
    record: Path | None  # per-interval CSV
    extra: dict[str, Any] = field(default_factory=dict)

    def all_points(self) -> list[Point]:
        """Every mapped point: readings, commands, then the clock's."""
        return [*self.readings.values(), *self.commands.values(),
                *(p for p in (self.clock_point, self.ack_point) if p is not None)]


def _table(data: Mapping[str, Any], key: str, where: str) -> dict[str, Any]:
    value = data.get(key, {})
    if not isinstance(value, dict):
        raise ConfigError(f"{where}{key}: a table expected")
    return value


class _Reader:
    """Typed access to one TOML table with the file and key in every error."""

    def __init__(self, path: Path, table: Mapping[str, Any], where: str) -> None:
        self.path, self.table, self.where = path, dict(table), where
        self.used: set[str] = set()

    def _err(self, key: str, what: str) -> ConfigError:
        return ConfigError(f"{self.path}: {self.where}{key}: {what}")

    def get(self, key: str, kind: type | tuple[type, ...], default: Any = ..., check: Callable[[Any], bool] | None = None,
            what: str = "") -> Any:
        self.used.add(key)
        if key not in self.table:
            if default is ...:
                raise self._err(key, f"missing{' (' + what + ')' if what else ''}")
            return default
        value = self.table[key]
        if kind is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if not isinstance(value, kind) or isinstance(value, bool) and kind is not bool:
            raise self._err(key, f"{type(value).__name__} {value!r} where {what or getattr(kind, '__name__', kind)} is expected")
        if check is not None and not check(value):
            raise self._err(key, f"{value!r} is not {what}")
        return value

    def done(self) -> None:
        unknown = sorted(set(self.table) - self.used)
        if unknown:
            raise ConfigError(f"{self.path}: {self.where}: unknown key(s) {', '.join(unknown)} (a typo?)")


def _point(path: Path, key: str, table: Any, devices: dict[str, Device], *, field_name: str = "",
           numeric: bool = True, text: bool = False) -> Point:
    if not isinstance(table, dict):
        raise ConfigError(f"{path}: {key}: a table expected (device, object, ...)")
    r = _Reader(path, table, key + ".")
    device_name = r.get("device", str, default=next(iter(devices)) if len(devices) == 1 else ..., what="a [devices.NAME]")
    if device_name not in devices:
        raise ConfigError(f"{path}: {key}.device: {device_name!r} is not one of [devices] ({', '.join(devices)})")
    obj = r.get("object", str, what="'type,instance', e.g. 'analog-input,1'")
    m = _OBJECT.match(obj.strip())
    if not m or m.group(1) not in OBJECT_TYPES:
        raise ConfigError(f"{path}: {key}.object: {obj!r} is not 'type,instance' with a type of "
                          f"{', '.join(sorted(OBJECT_TYPES))}")
    object_type, instance = m.group(1), int(m.group(2))
    prop = r.get("property", str, default="present-value")
    units = r.get("units", str, default=None)
    if text:
        if object_type != "characterstring-value" or units is not None:
            raise ConfigError(f"{path}: {key}: a characterstring-value object without units expected")
    elif numeric:
        if object_type in BINARY_TYPES:
            if units is not None:
                raise ConfigError(f"{path}: {key}.units: a binary object has no units (active = 1, inactive = 0)")
            if QUANTITY.get(field_name) != "fraction":
                raise ConfigError(f"{path}: {key}.object: a binary object can only give a fraction (occupancy)")
        elif units is None:
            raise ConfigError(f"{path}: {key}.units: missing (one of {', '.join(sorted(UNITS))})")
        elif units not in UNITS:
            raise ConfigError(f"{path}: {key}.units: {units!r} is not one of {', '.join(sorted(UNITS))}")
        elif UNITS[units][0] != QUANTITY[field_name]:
            raise ConfigError(f"{path}: {key}.units: {units} is a {UNITS[units][0]}, {field_name} is a "
                              f"{QUANTITY[field_name]}")
    scale = r.get("scale", float, default=1.0, check=lambda v: math.isfinite(v) and v != 0, what="a non-zero number")
    offset = r.get("offset", float, default=0.0, check=math.isfinite, what="a finite number")
    sample = r.get("sample", str, default=DEFAULT_SAMPLE.get(field_name, "last"),
                   check=lambda v: v in SAMPLE_MODES, what=" or ".join(SAMPLE_MODES))
    default_low, default_high = SERVICE_RANGES.get(field_name, (-math.inf, math.inf))
    low = r.get("min", float, default=default_low, check=math.isfinite, what="a finite number")
    high = r.get("max", float, default=default_high, check=math.isfinite, what="a finite number")
    if low >= high:
        raise ConfigError(f"{path}: {key}: min {low} must be below max {high}")
    r.done()
    return Point(key, field_name, devices[device_name], object_type, instance, prop, units, scale, offset,
                 sample, low, high)


def load(path: str | Path, environ: Mapping[str, str] | None = None) -> GatewayConfig:
    """Read and validate a gateway TOML file; raise ConfigError naming the key that is wrong."""
    path = Path(path)
    environ = os.environ if environ is None else environ
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"{path}: {exc}") from exc
    base = path.parent

    def rel(p: str) -> Path:
        return (base / p) if not Path(p).is_absolute() else Path(p)

    top = _Reader(path, data, "")
    for key in ("service", "bacnet", "clock", "devices", "readings", "commands", "gateway"):
        _table(data, key, "")
        top.used.add(key)
    top.done()

    svc = _Reader(path, _table(data, "service", ""), "service.")
    url = svc.get("url", str, default="", what="the service's base URL")
    credentials_file = svc.get("credentials", str, default=None)
    building_id = svc.get("building_id", str, default=None)
    token_env = svc.get("token_env", str, default="MODNN_GATEWAY_TOKEN")
    timeout_s = svc.get("timeout_s", float, default=2.0, check=lambda v: 0 < v <= 60, what="within (0, 60] s")
    batch_size = svc.get("batch_size", int, default=1000, check=lambda v: 1 <= v <= 1000, what="within 1..1000")
    svc.done()
    timezone_default = ""
    if credentials_file is not None:
        if building_id is not None:
            raise ConfigError(f"{path}: service: give credentials or building_id, not both")
        from .credentials import CredentialsError, load_credentials

        try:
            creds = load_credentials(rel(credentials_file))
        except CredentialsError as exc:
            raise ConfigError(f"{path}: service.credentials: {exc}") from None
        building_id, token = creds.building_id, creds.gateway_token
        url = url or creds.service_url
        timezone_default = creds.timezone
    else:
        if building_id is None:
            raise ConfigError(f"{path}: service: building_id (with the token in ${token_env}) or credentials missing")
        token = environ.get(token_env, "").strip()
        if not token:
            raise ConfigError(f"{path}: service.token_env: the environment variable {token_env} is not set")
    if not re.match(r"^https?://", url):
        raise ConfigError(f"{path}: service.url: {url!r} is not an http(s) URL")

    bac = _Reader(path, _table(data, "bacnet", ""), "bacnet.")
    bacnet_address = bac.get("address", str, what="the gateway's own address, e.g. '192.168.1.20/24:47808'")
    device_instance = bac.get("device_instance", int, default=4001,
                              check=lambda v: 0 <= v < 4194303, what="within 0..4194302")
    bacnet_timeout_s = bac.get("timeout_s", float, default=1.0, check=lambda v: 0 < v <= 30, what="within (0, 30] s")
    bacnet_retries = bac.get("retries", int, default=1, check=lambda v: 0 <= v <= 5, what="within 0..5")
    bac.done()

    devices: dict[str, Device] = {}
    for name, table in _table(data, "devices", "").items():
        if not isinstance(table, dict):
            raise ConfigError(f"{path}: devices.{name}: a table expected (address = 'IP:port')")
        d = _Reader(path, table, f"devices.{name}.")
        address = d.get("address", str, what="'IP:port' or 'host:port'")
        d.done()
        if not re.match(r"^[A-Za-z0-9.\-]+(/\d+)?(:\d+)?$", address):
            raise ConfigError(f"{path}: devices.{name}.address: {address!r} is not 'IP:port' or 'host:port'")
        devices[name] = Device(name, address)
    if not devices:
        raise ConfigError(f"{path}: devices: at least one [devices.NAME] with its address")

    readings_table = _table(data, "readings", "")
    unknown = sorted(set(readings_table) - set(READING_FIELDS))
    missing = [f for f in READING_FIELDS if f not in readings_table]
    if unknown or missing:
        raise ConfigError(f"{path}: readings: every reading field is mapped once ({', '.join(READING_FIELDS)}); "
                          + (f"unknown: {', '.join(unknown)}; " if unknown else "")
                          + (f"missing: {', '.join(missing)}" if missing else ""))
    readings = {f: _point(path, f"readings.{f}", readings_table[f], devices, field_name=f) for f in READING_FIELDS}

    cmd_table = dict(_table(data, "commands", ""))
    priority = cmd_table.pop("priority", 10)
    on_fallback = cmd_table.pop("on_fallback", "relinquish")
    if isinstance(priority, bool) or not isinstance(priority, int) or not 1 <= priority <= 16:
        raise ConfigError(f"{path}: commands.priority: {priority!r} is not a BACnet priority within 1..16")
    if on_fallback not in ON_FALLBACK:
        raise ConfigError(f"{path}: commands.on_fallback: {on_fallback!r} is not one of {', '.join(ON_FALLBACK)}")
    unknown = sorted(set(cmd_table) - set(COMMAND_FIELDS))
    if unknown:
        raise ConfigError(f"{path}: commands: unknown {', '.join(unknown)} (valid: {', '.join(COMMAND_FIELDS)}, "
                          "priority, on_fallback)")
    if not cmd_table:
        raise ConfigError(f"{path}: commands: map at least one of {', '.join(COMMAND_FIELDS)}")
    commands = {f: _point(path, f"commands.{f}", cmd_table[f], devices, field_name=f) for f in COMMAND_FIELDS
                if f in cmd_table}
    for p in commands.values():
        if p.object_type not in ("analog-output", "analog-value"):
            raise ConfigError(f"{path}: {p.key}.object: a command goes to a commandable analog-output or "
                              f"analog-value, not {p.object_type}")

    clk = _Reader(path, _table(data, "clock", ""), "clock.")
    source = clk.get("source", str, default="wall", check=lambda v: v in ("wall", "device"), what="wall or device")
    tz_name = clk.get("timezone", str, default=timezone_default or ..., what="the building's IANA time zone")
    sample_s = clk.get("sample_s", float, default=60.0, check=lambda v: 1 <= v <= 900, what="within [1, 900] s")
    poll_max_s = clk.get("poll_max_s", float, default=0.25, check=lambda v: 0 < v <= 10, what="within (0, 10] s")
    clock_table, ack_table = clk.get("point", dict, default=None), clk.get("ack", dict, default=None)
    wait_for_training = clk.get("wait_for_training", bool, default=False)
    training_wait_max_s = clk.get("training_wait_max_s", float, default=3600.0, check=lambda v: v > 0,
                                  what="a positive number of seconds")
    clk.done()
    if wait_for_training and source != "device":
        raise ConfigError(f"{path}: clock.wait_for_training holds a simulated clock: it goes with source = 'device'")
    try:
        timezone = ZoneInfo(tz_name)
    except (ZoneInfoNotFoundError, ValueError):
        raise ConfigError(f"{path}: clock.timezone: {tz_name!r} is not an IANA time zone") from None
    clock_point = ack_point = None
    if source == "device":
        if clock_table is None:
            raise ConfigError(f"{path}: clock.point: the device's simulated-time point is needed with source = 'device'")
        clock_point = _point(path, "clock.point", clock_table, devices, numeric=False, text=True)
        if ack_table is not None:
            ack_point = _point(path, "clock.ack", ack_table, devices, numeric=False, text=True)
    elif clock_table is not None or ack_table is not None:
        raise ConfigError(f"{path}: clock.point/ack go with source = 'device'")

    gw = _Reader(path, _table(data, "gateway", ""), "gateway.")
    spool = rel(gw.get("spool", str, default="gateway_unsent_readings.jsonl"))
    record = gw.get("record", str, default=None)
    gw.done()
    return GatewayConfig(
        path=path, service_url=url, building_id=building_id, token=token, timeout_s=timeout_s,
        batch_size=batch_size, bacnet_address=bacnet_address, device_instance=device_instance,
        bacnet_timeout_s=bacnet_timeout_s, bacnet_retries=bacnet_retries, clock_source=source,
        timezone=timezone, sample_s=sample_s, clock_point=clock_point, ack_point=ack_point,
        poll_max_s=poll_max_s, wait_for_training=wait_for_training, training_wait_max_s=training_wait_max_s,
        devices=devices, readings=readings, commands=commands, priority=priority,
        on_fallback=on_fallback, spool=spool, record=None if record is None else rel(record),
    )
