"""BACnet/IP client side of the gateway, on bacpypes3: read points, write and relinquish commands.

Devices are addressed directly (no Who-Is: loopback and many site networks have no broadcast).
Every request has the gateway's own timeout and retries; a device that stops answering is logged
once, and once again when it answers (UDP has no connection: "reconnecting" is the next request
that gets an answer, with the host name resolved again). Reads go as one ReadPropertyMultiple per
device (value and status-flags of every point); a device that rejects the service is read one
property at a time from then on.
"""

from __future__ import annotations

import asyncio
import ipaddress
import logging
import math
import socket
import struct
import time
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from .config import BINARY_TYPES, Device, Point

logger = logging.getLogger(__name__)

DEFAULT_PORT = 47808


def real_value(x: float) -> float:
    """The shortest decimal a BACnet REAL (float32) came from (0.16 written as REAL applies as 0.16)."""
    if not math.isfinite(x):
        return x
    packed = struct.pack("<f", x)
    for digits in range(6, 10):
        candidate = float(f"{x:.{digits}g}")
        if struct.pack("<f", candidate) == packed:
            return candidate
    return x


class PointError(Exception):
    """A point gave no usable value; ``kind`` is short (timeout, unknown-object, fault, range, ...)."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


@dataclass(frozen=True)
class Sample:
    """One read of a point: its raw BACnet value and, for numbers, the value in the service's unit."""

    raw: Any
    value: float | str


def _status_problem(flags: Any) -> str | None:
    """'fault' / 'out-of-service' when the status flags say the value is not a measurement."""
    if flags is None:
        return None
    try:
        bits = list(flags)
    except TypeError:
        return None
    if len(bits) > 1 and bits[1]:
        return "fault"
    if len(bits) > 3 and bits[3]:
        return "out-of-service"
    return None


def to_number(point: Point, raw: Any) -> float:
    """The raw present value as a number in the point's unit; PointError if it is none."""
    from bacpypes3.primitivedata import Null, Real

    if raw is None or isinstance(raw, Null):
        raise PointError("null", f"{point.label}: the device answered null")
    if point.object_type in BINARY_TYPES:
        try:
            return 1.0 if int(raw) == 1 else 0.0
        except (TypeError, ValueError):
            text = str(raw)
            if text in ("active", "inactive"):
                return 1.0 if text == "active" else 0.0
            raise PointError("type", f"{point.label}: {raw!r} is not active/inactive") from None
    if isinstance(raw, bool) or not isinstance(raw, int | float):
        raise PointError("type", f"{point.label}: {type(raw).__name__} {raw!r} is not a number")
    value = real_value(float(raw)) if isinstance(raw, Real) else float(raw)
    if not math.isfinite(value):
        raise PointError("not-finite", f"{point.label}: the device answered {value}")
    return value


def convert(point: Point, raw: Any) -> Sample:
    """A read value checked and converted to the service's unit (range included); PointError otherwise."""
    if point.object_type == "characterstring-value":
        return Sample(raw, str(raw))
    number = to_number(point, raw)
    value = point.to_service(number)
    if not point.low <= value <= point.high:
        unit = f" {point.units}" if point.units else ""
        shown = f"{number:g}{unit}" + ("" if value == number else f" = {value:g} in the service's unit")
        raise PointError("range", f"{point.label}: {shown}, outside the plausible range [{point.low:g}, {point.high:g}]")
    return Sample(raw, value)


def _error_kind(exc: BaseException) -> str:
    reason = getattr(exc, "reason", None)
    text = str(reason if reason is not None else exc) or type(exc).__name__
    return text.replace(" ", "-")


class BacnetClient:
    """One bacpypes3 application (the gateway's own device) and the requests the gateway makes."""

    def __init__(self, address: str, device_instance: int, *, timeout_s: float = 1.0, retries: int = 1,
                 name: str = "modnn-gateway") -> None:
        self.address = address
        self.device_instance = device_instance
        self.timeout_s = timeout_s
        self.retries = retries
        self.name = name
        self.app: Any = None
        self._targets: dict[str, Any] = {}  # device name -> resolved bacpypes3 Address
        self._down_since: dict[str, float] = {}  # device name -> monotonic time of the first failure
        self._no_rpm: set[str] = set()  # devices that reject ReadPropertyMultiple
        self.requests = 0
        self.timeouts = 0

    async def start(self) -> None:
        """Bind the gateway's BACnet/IP address (in the running event loop)."""
        from bacpypes3.app import Application
        from bacpypes3.local.device import DeviceObject
        from bacpypes3.local.networkport import NetworkPortObject

        device = DeviceObject(objectIdentifier=("device", self.device_instance), objectName=self.name,
                              vendorIdentifier=999)
        port = NetworkPortObject(self.address, objectIdentifier=("network-port", 1), objectName="NetworkPort-1")
        self.app = Application.from_object_list([device, port])

    def close(self) -> None:
        """Release the socket."""
        if self.app is not None:
            self.app.close()
            self.app = None

    # -- addressing and reachability -----------------------------------------------------
    def _target(self, device: Device) -> Any:
        from bacpypes3.pdu import Address

        target = self._targets.get(device.name)
        if target is None:
            host, _, port = device.address.partition(":")
            host = host.split("/")[0]
            try:
                ipaddress.IPv4Address(host)
            except ValueError:
                try:
                    host = socket.getaddrinfo(host, None, socket.AF_INET)[0][4][0]
                except OSError as exc:
                    self._unanswered(device, f"cannot resolve {host!r}: {exc}")
                    raise PointError("resolve", f"device {device.name}: cannot resolve {host!r}: {exc}") from None
            target = Address(f"{host}:{port or DEFAULT_PORT}")
            self._targets[device.name] = target
        return target

    def _answered(self, device: Device) -> None:
        since = self._down_since.pop(device.name, None)
        if since is not None:
            logger.warning("device %s (%s) answers again after %.1f s", device.name, device.address,
                           time.monotonic() - since)

    def _unanswered(self, device: Device, what: str) -> None:
        if device.name not in self._down_since:
            self._down_since[device.name] = time.monotonic()
            logger.warning("device %s (%s) is not answering (%s); retrying at every read", device.name,
                           device.address, what)
        self._targets.pop(device.name, None)  # resolve the host name again: it may have moved

    def is_down(self, device: Device) -> bool:
        """True while the device has not answered since its last timeout."""
        return device.name in self._down_since

    async def _request(self, device: Device, make: Any) -> Any:
        """Await ``make(target)`` with the timeout and retries; PointError on timeout or a BACnet error."""
        from bacpypes3.apdu import ErrorRejectAbortNack

        for attempt in range(self.retries + 1):
            target = self._target(device)
            self.requests += 1
            try:
                result = await asyncio.wait_for(make(target), self.timeout_s)
            except TimeoutError:
                self.timeouts += 1
                if attempt < self.retries:
                    continue
                self._unanswered(device, f"no answer within {self.timeout_s:g} s")
                raise PointError("timeout", f"device {device.name} ({device.address}): no answer within "
                                            f"{self.timeout_s:g} s") from None
            except ErrorRejectAbortNack as exc:
                self._answered(device)
                raise PointError(_error_kind(exc), f"device {device.name}: {exc}") from None
            except OSError as exc:
                self._unanswered(device, str(exc))
                raise PointError("network", f"device {device.name}: {exc}") from None
            self._answered(device)
            if isinstance(result, ErrorRejectAbortNack):
                raise PointError(_error_kind(result), f"device {device.name}: {result}")
            return result
        raise AssertionError("unreachable")

    # -- reads ---------------------------------------------------------------------------
    async def read(self, points: Iterable[Point], *, status: bool = True) -> dict[str, Sample | PointError]:
        """Read every point (concurrently per device); each key maps to a Sample or the PointError."""
        by_device: dict[str, list[Point]] = {}
        for p in points:
            by_device.setdefault(p.device.name, []).append(p)
        results: dict[str, Sample | PointError] = {}
        parts = await asyncio.gather(*(self._read_device(ps, status) for ps in by_device.values()))
        for part in parts:
            results.update(part)
        return results

    async def _read_device(self, points: list[Point], status: bool) -> dict[str, Sample | PointError]:
        device = points[0].device
        if device.name not in self._no_rpm and (len(points) > 1 or status):
            try:
                return await self._read_multiple(device, points, status)
            except PointError as exc:
                if exc.kind in ("unrecognized-service", "service-request-denied", "segmentation-not-supported"):
                    logger.warning("device %s rejects ReadPropertyMultiple (%s): reading one property at a time",
                                   device.name, exc.kind)
                    self._no_rpm.add(device.name)
                else:
                    return dict.fromkeys((p.key for p in points), exc)
        out: dict[str, Sample | PointError] = {}
        for p in points:
            try:
                raw = await self.read_property(p, p.prop)
                if status and p.object_type != "characterstring-value":
                    problem = _status_problem(await self.read_property(p, "status-flags"))
                    if problem:
                        raise PointError(problem, await self._fault_text(p, problem))
                out[p.key] = convert(p, raw)
            except PointError as exc:
                out[p.key] = exc
                if exc.kind == "timeout":  # the device is away: do not wait once per point
                    for q in points:
                        out.setdefault(q.key, exc)
                    break
        return out

    async def _read_multiple(self, device: Device, points: list[Point], status: bool) -> dict[str, Sample | PointError]:
        from bacpypes3.primitivedata import ObjectIdentifier

        params: list[Any] = []
        for p in points:
            props = [p.prop]
            if status and p.object_type != "characterstring-value":
                props.append("status-flags")
            params.extend([ObjectIdentifier(p.object_id), props])
        answer = await self._request(device, lambda target: self.app.read_property_multiple(target, list(params)))
        values: dict[tuple[str, str], Any] = {}
        for objid, prop, _index, value in answer or []:
            values[(f"{objid[0]},{objid[1]}", str(prop))] = value
        out: dict[str, Sample | PointError] = {}
        for p in points:
            raw = values.get((p.object_id, p.prop))
            try:
                if raw is None or _is_error(raw):
                    raise PointError(_error_code(raw), f"{p.label}: {_error_code(raw)}")
                if status and p.object_type != "characterstring-value":
                    problem = _status_problem(values.get((p.object_id, "status-flags")))
                    if problem:
                        raise PointError(problem, await self._fault_text(p, problem))
                out[p.key] = convert(p, raw)
            except PointError as exc:
                out[p.key] = exc
        return out

    async def _fault_text(self, point: Point, problem: str) -> str:
        try:
            reliability = await self.read_property(point, "reliability")
        except PointError:
            reliability = None
        extra = f", reliability {reliability}" if reliability is not None else ""
        return f"{point.label}: status {problem}{extra}: not a measurement"

    async def read_property(self, point: Point, prop: str) -> Any:
        """One ReadProperty of the point's object (PointError on failure)."""
        from bacpypes3.primitivedata import ObjectIdentifier

        objid = ObjectIdentifier(point.object_id)
        return await self._request(point.device, lambda target: self.app.read_property(target, objid, prop))

    # -- writes --------------------------------------------------------------------------
    async def command(self, point: Point, value: float | None, priority: int) -> None:
        """Write ``value`` (service unit) at ``priority``; None writes null there (relinquish)."""
        from bacpypes3.primitivedata import Null, ObjectIdentifier

        objid = ObjectIdentifier(point.object_id)
        payload: Any = Null(()) if value is None else float(point.from_service(value))
        await self._request(point.device, lambda target: self.app.write_property(
            target, objid, point.prop, payload, priority=priority))

    async def write_text(self, point: Point, text: str) -> None:
        """Write a character string (the device clock's acknowledgement)."""
        from bacpypes3.primitivedata import ObjectIdentifier

        objid = ObjectIdentifier(point.object_id)
        await self._request(point.device, lambda target: self.app.write_property(target, objid, point.prop, text))


def _is_error(value: Any) -> bool:
    return type(value).__name__ in ("ErrorType", "Error") or hasattr(value, "errorCode")


def _error_code(value: Any) -> str:
    if value is None:
        return "missing"
    code = getattr(value, "errorCode", None)
    return str(code) if code is not None else str(value)
