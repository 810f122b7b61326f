"""The simulated house as a BACnet/IP device (`modnn-bridge run --controller bacnet --bacnet-address IP:PORT`).

The house's measurements are present values; the supply airflow and the cooling setpoint are
commandable objects whose relinquish default is the bridge's own on-off control (the BMS's own
control): when no priority holds a value, the baseline decides.

    object                    name                          units
    analog-input,1            zone air temperature          degrees-celsius   at the interval's end
    analog-input,2            outdoor air temperature       degrees-celsius   interval mean
    analog-input,3            global horizontal solar       watts-per-square-meter
    binary-input,1            occupancy                     active: occupied during the interval
    analog-input,4            zone sensible hvac power      watts             + heating / - cooling
    analog-input,5            supply airflow                cubic-meters-per-second  measured mean
    analog-output,1           supply airflow command        cubic-meters-per-second  0..0.16, commandable
    analog-value,1            cooling setpoint              degrees-celsius   commandable; default 24 / 32
    characterstring-value,1   simulation time               the end of the latest interval (ISO 8601)
    characterstring-value,2   gateway interval done         a gateway writes the time it has handled
    binary-value,1            simulation hold               active: the simulation waits before the next interval

At every interval start t the device publishes the reading of the interval ending at t, then the
time t, and waits until a gateway writes t to characterstring-value,2 (after writing or
relinquishing its commands) or `step_timeout_s` passes; then the airflow object's present value
(the highest priority, else the baseline at the setpoint object's present value) runs the
interval. So a simulated summer goes as fast as the gateway answers. Before the first recorded
interval the measurements report fault (there is no reading yet).

bacpypes3 runs in its own thread with its own event loop; EnergyPlus stays in the calling thread
(and is imported only when a device starts: importing this module registers the "bacnet" controller).
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import replace
from datetime import datetime
from typing import Any

from gateway.bacnet import real_value

from .building import MAX_AIRFLOW_M3S
from .controllers import (
    CONTROLLERS,
    SOURCE_BACNET,
    SOURCE_LOCAL_BASELINE,
    BaselineController,
    Decision,
    StepContext,
)

logger = logging.getLogger(__name__)

DEFAULT_INSTANCE = 599
MEASUREMENTS = (
    # (reading field, object type, instance, name, units)
    ("zone_temp_c", "analog-input", 1, "zone air temperature", "degrees-celsius"),
    ("outdoor_temp_c", "analog-input", 2, "outdoor air temperature", "degrees-celsius"),
    ("solar_w_m2", "analog-input", 3, "global horizontal solar", "watts-per-square-meter"),
    ("occupancy", "binary-input", 1, "occupancy", None),
    ("hvac_power_w", "analog-input", 4, "zone sensible hvac power", "watts"),
    ("supply_airflow_m3s", "analog-input", 5, "supply airflow", "cubic-meters-per-second"),
)
AIRFLOW_OBJECT = ("analog-output", 1)
SETPOINT_OBJECT = ("analog-value", 1)
CLOCK_OBJECT = ("characterstring-value", 1)
ACK_OBJECT = ("characterstring-value", 2)
HOLD_OBJECT = ("binary-value", 1)


def _prop_name(obj: Any, attr: Any) -> str:
    return obj._property_identifier_class(attr).attr if isinstance(attr, int) else str(attr)


def _classes() -> dict[str, type]:
    """bacpypes3 object classes with the device's write rules (imported only when a device runs)."""
    from bacpypes3.errors import PropertyError
    from bacpypes3.local.analog import AnalogInputObject, AnalogOutputObject, AnalogValueObjectCmd
    from bacpypes3.local.binary import BinaryInputObject, BinaryValueObject
    from bacpypes3.local.object import Object as LocalObject
    from bacpypes3.object import CharacterStringValueObject

    class Measured:
        """A sensor: its present value is the simulation's (write access denied)."""

        async def write_property(self, attr: Any, value: Any, index: Any = None, priority: Any = None) -> None:
            if _prop_name(self, attr) == "presentValue":
                raise PropertyError("writeAccessDenied")
            await super().write_property(attr, value, index, priority)  # type: ignore[misc]

    class MeasuredAnalog(Measured, AnalogInputObject):
        pass

    class MeasuredBinary(Measured, BinaryInputObject):
        pass

    class Bounded:
        """A commandable analog object that refuses values outside [minPresValue, maxPresValue]."""

        async def write_property(self, attr: Any, value: Any, index: Any = None, priority: Any = None) -> None:
            if _prop_name(self, attr) == "presentValue" and value is not None and not hasattr(value, "null"):
                try:
                    number = float(value)
                except (TypeError, ValueError):
                    number = None
                if number is not None and not (self.minPresValue <= number <= self.maxPresValue):  # type: ignore[attr-defined]
                    raise PropertyError("valueOutOfRange")
            await super().write_property(attr, value, index, priority)  # type: ignore[misc]

    class Airflow(Bounded, AnalogOutputObject):
        pass

    class Setpoint(Bounded, AnalogValueObjectCmd):
        pass

    class Text(LocalObject, CharacterStringValueObject):
        """A text value; ``_on_write`` (if set) hears every written present value, ``_read_only`` denies them."""

        _on_write: Callable[[str], None] | None = None
        _read_only = False

        async def write_property(self, attr: Any, value: Any, index: Any = None, priority: Any = None) -> None:
            is_value = _prop_name(self, attr) == "presentValue"
            if is_value and self._read_only:
                raise PropertyError("writeAccessDenied")
            await super().write_property(attr, value, index, priority)
            if is_value and self._on_write is not None:
                self._on_write(str(self.presentValue))

    return {"analog": MeasuredAnalog, "binary": MeasuredBinary, "airflow": Airflow, "setpoint": Setpoint,
            "text": Text, "hold": BinaryValueObject}


class BacnetDevice:
    """The bacpypes3 application of the house, in a thread of its own; ``call`` runs code on its loop."""

    def __init__(self, address: str, instance: int = DEFAULT_INSTANCE, name: str = "modnn simulated house") -> None:
        self.address = address
        self.instance = instance
        self.name = name
        self.loop: asyncio.AbstractEventLoop | None = None
        self.app: Any = None
        self.objects: dict[tuple[str, int], Any] = {}
        self.on_ack: Callable[[str], None] | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None

    def start(self, timeout_s: float = 10.0) -> None:
        """Bind the address and serve; raise if it cannot."""
        self._thread = threading.Thread(target=self._serve, name="bacnet-device", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            raise RuntimeError(f"the BACnet device on {self.address} did not start within {timeout_s:g} s")
        if self._error is not None:
            raise RuntimeError(f"the BACnet device cannot bind {self.address}: {self._error}") from self._error

    def _serve(self) -> None:
        loop = asyncio.new_event_loop()
        self.loop = loop
        asyncio.set_event_loop(loop)
        try:
            loop.run_until_complete(self._build())
        except BaseException as exc:  # noqa: BLE001 - reported to start()
            self._error = exc
            self._ready.set()
            loop.close()
            return
        self._ready.set()
        try:
            loop.run_forever()
        finally:
            if self.app is not None:
                self.app.close()
            loop.run_until_complete(asyncio.sleep(0))
            loop.close()

    async def _build(self) -> None:
        from bacpypes3.app import Application
        from bacpypes3.basetypes import EngineeringUnits, Polarity, Reliability, StatusFlags
        from bacpypes3.local.device import DeviceObject
        from bacpypes3.local.networkport import NetworkPortObject

        c = _classes()
        fault = StatusFlags([0, 1, 0, 0])
        objects: list[Any] = []
        for field_name, otype, inst, name, units in MEASUREMENTS:
            kw: dict[str, Any] = dict(objectIdentifier=(otype, inst), objectName=name, statusFlags=fault,
                                      reliability=Reliability("unreliableOther"), outOfService=False,
                                      description=f"reading field {field_name}")
            if otype == "binary-input":
                objects.append(c["binary"](presentValue="inactive", polarity=Polarity("normal"), **kw))
            else:
                objects.append(c["analog"](presentValue=0.0, units=EngineeringUnits(units), covIncrement=0.0, **kw))
        ok = StatusFlags([0, 0, 0, 0])
        objects.append(c["airflow"](
            objectIdentifier=AIRFLOW_OBJECT, objectName="supply airflow command", presentValue=0.0,
            relinquishDefault=0.0, units=EngineeringUnits("cubicMetersPerSecond"), statusFlags=ok,
            minPresValue=0.0, maxPresValue=MAX_AIRFLOW_M3S, covIncrement=0.0, outOfService=False,
            description="relinquish default: the on-off baseline (the BMS's own control)"))
        objects.append(c["setpoint"](
            objectIdentifier=SETPOINT_OBJECT, objectName="cooling setpoint", presentValue=24.0,
            relinquishDefault=24.0, units=EngineeringUnits("degreesCelsius"), statusFlags=ok,
            minPresValue=10.0, maxPresValue=40.0, covIncrement=0.0, outOfService=False,
            description="relinquish default: the occupancy schedule's setpoint (24 / 32 C)"))
        clock = c["text"](objectIdentifier=CLOCK_OBJECT, objectName="simulation time", presentValue="",
                          statusFlags=ok, description="end of the latest simulated interval (ISO 8601)")
        clock._read_only = True
        ack = c["text"](objectIdentifier=ACK_OBJECT, objectName="gateway interval done", presentValue="",
                        statusFlags=ok, description="a gateway writes the simulation time it has handled")
        ack._on_write = self._acked
        hold = c["hold"](objectIdentifier=HOLD_OBJECT, objectName="simulation hold", presentValue="inactive",
                         statusFlags=ok, outOfService=False,
                         description="active: the simulation waits before its next interval")
        objects += [clock, ack, hold]
        device = DeviceObject(objectIdentifier=("device", self.instance), objectName=self.name, vendorIdentifier=999,
                              description="EnergyPlus virtual house (modnn-bridge)")
        port = NetworkPortObject(self.address, objectIdentifier=("network-port", 1), objectName="NetworkPort-1")
        self.app = Application.from_object_list([device, port, *objects])
        for obj in objects:
            oid = obj.objectIdentifier
            self.objects[(str(oid[0]), int(oid[1]))] = obj

    def _acked(self, text: str) -> None:
        if self.on_ack is not None:
            self.on_ack(text)

    def call(self, fn: Callable[[], Any], timeout_s: float = 10.0) -> Any:
        """Run ``fn()`` on the device's loop (objects are touched there only) and return its result."""
        assert self.loop is not None

        async def run() -> Any:
            return fn()

        return asyncio.run_coroutine_threadsafe(run(), self.loop).result(timeout_s)

    def obj(self, key: tuple[str, int]) -> Any:
        return self.objects[key]

    def stop(self) -> None:
        """Stop serving and release the socket."""
        if self.loop is not None and self._thread is not None and self._thread.is_alive():
            self.loop.call_soon_threadsafe(self.loop.stop)
            self._thread.join(10)


class BacnetController:
    """The engine's controller: publish, wait for the gateway, apply the priority arrays' result."""

    stats_key = "bacnet"  # kpis.json["bacnet"]

    def __init__(self, device: BacnetDevice, *, baseline: BaselineController, step_timeout_s: float = 10.0,
                 pause_at: Iterable[datetime] = (), hold_poll_s: float = 0.02,
                 progress: Callable[[str], None] | None = None,
                 on_publish: Callable[[str, BacnetDevice], None] | None = None) -> None:
        self.device = device
        self.baseline = baseline
        self.step_timeout_s = step_timeout_s
        self.pause_at = {self._key(t) for t in pause_at}
        self.hold_poll_s = hold_poll_s
        self.progress = progress or (lambda msg: logger.warning("%s", msg))
        self.on_publish = on_publish  # (time, device) on the device's loop before the time moves: fault injection
        self.pending: dict[str, Any] | None = None  # the reading of the interval that just ended
        self._ctx: StepContext | None = None  # the interval now published
        self._resolved: tuple[float, int | None, float, int | None] | None = None  # at its acknowledgement
        self.published = ""  # the simulation time now shown
        self._acked = threading.Event()
        self.acks = 0
        self.timeouts = 0
        self.holds = 0
        self.priorities: Counter[str] = Counter()  # active priority of the airflow per interval
        self.wait_ms: list[float] = []  # per interval: from publishing t to the gateway's acknowledgement
        device.on_ack = self._on_ack

    @staticmethod
    def _key(t: datetime) -> str:
        return t.replace(tzinfo=None).isoformat(timespec="minutes")

    def _on_ack(self, text: str) -> None:  # on the device's loop
        if text and text == self.published and not self._acked.is_set():
            ctx = self._ctx
            self._resolved = None if ctx is None else self._resolve(ctx)  # EnergyPlus needs no trip here
            self._acked.set()

    # -- Controller protocol -------------------------------------------------------------
    def on_reading(self, reading: dict[str, Any]) -> None:
        """Keep the finished interval's reading; it is published at the next interval's start."""
        self.pending = reading

    def decide(self, ctx: StepContext) -> Decision:
        """Publish the reading and the time, wait for the gateway, return what the priority arrays say."""
        t = ctx.interval_start
        self._hold_then_publish(t.isoformat(), ctx, pause=self._key(t) in self.pause_at)
        t0 = time.perf_counter()
        acked = self._acked.wait(self.step_timeout_s)
        wait_ms = (time.perf_counter() - t0) * 1e3
        resolved = self._resolved
        if acked and resolved is not None:
            self.acks += 1
            self.wait_ms.append(wait_ms)
        else:
            if not acked:
                self.timeouts += 1
                self.progress(f"no gateway acknowledged {t.isoformat()} within {self.step_timeout_s:g} s: the "
                              "interval runs with the priority arrays as they are")
            resolved = self.device.call(lambda: self._resolve(ctx))
        airflow, priority, setpoint, sp_priority = resolved
        self.priorities["relinquish-default" if priority is None else f"priority-{priority}"] += 1
        if priority is None:
            source = SOURCE_LOCAL_BASELINE
            reason = f"relinquish default: on-off baseline at {setpoint:g} C"
        else:
            source = SOURCE_BACNET
            reason = f"bacnet priority {priority}"
        if sp_priority is not None:
            reason += f"; setpoint {setpoint:g} C at priority {sp_priority}"
        return Decision(airflow, setpoint, source, reason, latency_ms=wait_ms)

    def close(self) -> None:
        """Publish the last reading (the run's end), give the gateway its turn, stop the device."""
        try:
            if self.pending is not None:
                end = datetime.fromisoformat(self.pending["timestamp"])
                self._hold_then_publish(end.isoformat(), None, pause=self._key(end) in self.pause_at)
                if self._acked.wait(self.step_timeout_s):
                    self.acks += 1
                else:
                    self.timeouts += 1
                    self.progress(f"no gateway acknowledged the last reading ({end.isoformat()})")
        finally:
            self.device.stop()

    def stats(self) -> dict[str, Any]:
        """Counters for kpis.json (under "bacnet")."""
        waits = sorted(self.wait_ms)
        return {
            "address": self.device.address,
            "acknowledged": self.acks,
            "step_timeouts": self.timeouts,
            "holds": self.holds,
            "airflow_priority_counts": dict(sorted(self.priorities.items())),
            "gateway_wait_ms_median": round(waits[len(waits) // 2], 3) if waits else None,
        }

    # -- on the device's loop --------------------------------------------------------------
    def _hold_then_publish(self, t_iso: str, ctx: StepContext | None, *, pause: bool) -> None:
        """One trip to the device's loop: unless held, publish the reading, then the time t."""
        self._acked.clear()
        reading = self.pending
        first = [True]

        def step() -> bool:
            from bacpypes3.basetypes import Reliability

            hold = self.device.obj(HOLD_OBJECT)
            if pause and first[0]:
                hold.presentValue = "active"
            first[0] = False
            if int(hold.presentValue) == 1:
                return False
            for field_name, otype, inst, _name, _units in MEASUREMENTS:
                obj = self.device.obj((otype, inst))
                if reading is None:
                    continue  # still fault: no interval has ended yet
                value = reading[field_name]
                if otype == "binary-input":
                    obj.presentValue = "active" if value >= 0.5 else "inactive"
                else:
                    obj.presentValue = float(value)
                obj.reliability = Reliability("noFaultDetected")  # status-flags follow: fault cleared
            if ctx is not None:
                sp = self.device.obj(SETPOINT_OBJECT)
                sp.relinquishDefault = ctx.setpoint_c
                sp.recalculating()
                self._baseline(ctx)
            if self.on_publish is not None:
                self.on_publish(t_iso, self.device)
            self._ctx, self._resolved = ctx, None
            self.published = t_iso
            self.device.obj(CLOCK_OBJECT).presentValue = t_iso  # last: the reading is complete before the time moves
            return True

        if self.device.call(step):
            return
        self.holds += 1
        self.progress(f"simulation held before {t_iso}: write inactive to binary-value,1 to go on")
        while not self.device.call(step):
            time.sleep(self.hold_poll_s)
        self.progress(f"simulation goes on at {t_iso}")

    def _baseline(self, ctx: StepContext) -> None:
        """The airflow's relinquish default: the on-off baseline at the setpoint object's present value."""
        setpoint = real_value(float(self.device.obj(SETPOINT_OBJECT).presentValue))
        decision = self.baseline.decide(replace(ctx, setpoint_c=setpoint))
        airflow = self.device.obj(AIRFLOW_OBJECT)
        airflow.relinquishDefault = decision.supply_airflow_m3s
        airflow.recalculating()

    def _resolve(self, ctx: StepContext) -> tuple[float, int | None, float, int | None]:
        self._baseline(ctx)  # the setpoint may have been commanded since the publication
        airflow = self.device.obj(AIRFLOW_OBJECT)
        setpoint = self.device.obj(SETPOINT_OBJECT)
        return (
            min(MAX_AIRFLOW_M3S, max(0.0, real_value(float(airflow.presentValue)))),
            _priority(airflow.currentCommandPriority),
            real_value(float(setpoint.presentValue)),
            _priority(setpoint.currentCommandPriority),
        )

def _priority(value: Any) -> int | None:
    """bacpypes3's OptionalUnsigned current-command-priority as an int (None: relinquish default)."""
    if value is None or getattr(value, "null", None) is not None:
        return None
    unsigned = getattr(value, "unsigned", None)
    return int(unsigned) if unsigned is not None else None


def make_bacnet_controller(cfg: Any) -> BacnetController:
    """The "bacnet" controller of SimulationConfig: bind the device, then run."""
    device = BacnetDevice(cfg.bacnet_address, cfg.bacnet_device_instance)
    device.start()
    return BacnetController(device, baseline=BaselineController(cfg.deadband_c),
                            step_timeout_s=cfg.bacnet_step_timeout_s, pause_at=cfg.bacnet_pause_at,
                            progress=cfg.progress_message)


CONTROLLERS["bacnet"] = make_bacnet_controller
