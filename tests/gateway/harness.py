"""In-process pieces for the gateway tests: the house's BACnet device without EnergyPlus, a gateway thread.

    house = House()                                   # BacnetDevice + BacnetController on 127.0.0.1
    with FakeService() as svc, GatewayThread(config(tmp, house, svc)) as gw:
        for t in intervals(8):
            house.step(t, reading_for(t))              # publish, wait for the gateway's acknowledgement
"""

from __future__ import annotations

import asyncio
import socket
import threading
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any

from gateway.config import GatewayConfig, load
from gateway.house import simulated_house_toml
from gateway.runner import Gateway
from simulator_bridge.bacnet_device import BacnetController, BacnetDevice
from simulator_bridge.controllers import BaselineController, Decision, StepContext

TZ = datetime.fromisoformat("2017-07-01T00:00:00-07:00").tzinfo
T0 = datetime(2017, 7, 1, 0, 0, tzinfo=TZ)
STEP = timedelta(minutes=15)


def free_udp_port(host: str) -> int:
    """A UDP port free on ``host`` right now (a loopback address)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def intervals(n: int, start: datetime = T0) -> list[datetime]:
    """The interval starts t0 + k * 15 min, k = 1..n (each publishes the reading that ended there)."""
    return [start + k * STEP for k in range(1, n + 1)]


def reading_for(end: datetime, **overrides: float) -> dict[str, Any]:
    """A plausible reading of the interval ending at ``end``, distinct per interval, REAL-exact."""
    k = int((end - T0) / STEP)
    values: dict[str, Any] = {
        "timestamp": end.isoformat(),
        "zone_temp_c": round(24.0 + 0.0125 * k, 4),
        "outdoor_temp_c": round(18.5 + 0.25 * k, 3),
        "solar_w_m2": round(12.5 * k, 2),
        "occupancy": 1.0 if k % 2 else 0.0,
        "hvac_power_w": round(-100.0 * k - 0.5, 2),
        "supply_airflow_m3s": round(0.01 * (k % 16), 5),
    }
    values.update(overrides)
    return values


# Present values of the house's analog inputs 1-5 for the check tests (zone, outdoor, solar, power, airflow).
CHECK_VALUES = {1: 24.5, 2: 31.25, 3: 640.0, 4: -1500.0, 5: 0.16}


class House:
    """The device of `--controller bacnet` driven by hand: one ``step`` per interval, no EnergyPlus."""

    def __init__(self, *, step_timeout_s: float = 5.0, on_publish: Any = None) -> None:
        self.port = free_udp_port("127.0.0.1")
        self.address = f"127.0.0.1:{self.port}"
        self.device = BacnetDevice(self.address)
        self.device.start()
        self.controller = BacnetController(self.device, baseline=BaselineController(), step_timeout_s=step_timeout_s,
                                           on_publish=on_publish, progress=lambda msg: None)
        self.decisions: dict[str, Decision] = {}
        self.previous_airflow = 0.0

    def step(self, t: datetime, reading: dict[str, Any] | None, zone_temp_c: float = 25.0,
             setpoint_c: float = 24.0) -> Decision:
        """Publish ``reading`` (of the interval ending at t) and t; return what the priority arrays applied."""
        if reading is not None:
            self.controller.on_reading(reading)
        ctx = StepContext(interval_start=t, zone_temp_c=zone_temp_c, setpoint_c=setpoint_c, occupied=True,
                          previous_airflow_m3s=self.previous_airflow)
        decision = self.controller.decide(ctx)
        self.previous_airflow = decision.supply_airflow_m3s
        self.decisions[t.isoformat()] = decision
        return decision

    def set_points(self) -> None:
        """Give every measured point of the device a fault-free value (what ``check`` then reads)."""

        def values() -> None:
            from bacpypes3.basetypes import Reliability

            for inst, v in CHECK_VALUES.items():
                obj = self.device.obj(("analog-input", inst))
                obj.presentValue, obj.reliability = v, Reliability("noFaultDetected")
            self.device.obj(("binary-input", 1)).reliability = Reliability("noFaultDetected")

        self.device.call(values)

    def close(self) -> None:
        self.controller.pending = None  # no final publication
        self.controller.close()


def config(tmp: Path, house: House, service_url: str, building_id: str = "b1", **toml: Any) -> GatewayConfig:
    """A gateway TOML for the hand-driven house (token in MODNN_GATEWAY_TOKEN), loaded."""
    gw_port = free_udp_port("127.0.0.2")
    text = simulated_house_toml(device_address=house.address, gateway_address=f"127.0.0.2:{gw_port}",
                                service_url=service_url, building_id=building_id,
                                spool=str(tmp / "spool.jsonl"), record=str(tmp / "record.csv"), **toml)
    path = tmp / "gateway.toml"
    path.write_text(text)
    return load(path, environ={"MODNN_GATEWAY_TOKEN": "gw-token"})


class GatewayThread:
    """A Gateway's run loop in a thread of its own (its own event loop); ``stop`` ends it as SIGTERM would."""

    def __init__(self, cfg: GatewayConfig, **kwargs: Any) -> None:
        self.cfg = cfg
        self.kwargs = kwargs
        self.gateway: Gateway | None = None
        self.loop: asyncio.AbstractEventLoop | None = None
        self.error: BaseException | None = None
        self._started = threading.Event()
        self._thread = threading.Thread(target=self._main, daemon=True)

    def _main(self) -> None:
        async def body() -> None:
            self.loop = asyncio.get_running_loop()
            self.gateway = Gateway(self.cfg, **self.kwargs)
            self._started.set()
            await self.gateway.run()

        try:
            asyncio.run(body())
        except BaseException as exc:  # noqa: BLE001 - reported by stop()
            self.error = exc
            self._started.set()

    def __enter__(self) -> GatewayThread:
        self._thread.start()
        assert self._started.wait(10), "the gateway did not start"
        return self

    def stop(self) -> None:
        if self.loop is not None and self.gateway is not None and self._thread.is_alive():
            self.loop.call_soon_threadsafe(self.gateway.stop.set)
        self._thread.join(15)
        assert not self._thread.is_alive(), "the gateway did not stop"
        if self.error is not None:
            raise self.error

    def __exit__(self, *exc: object) -> None:
        self.stop()


class Probe:
    """A BACnet client of the test's own (its thread, its loop): read the device's clock, release a hold."""

    def __init__(self, device_address: str) -> None:
        from gateway.bacnet import BacnetClient
        from gateway.config import Device, Point

        self.client = BacnetClient(f"127.0.0.3:{free_udp_port('127.0.0.3')}", 4099, timeout_s=1.0, retries=0,
                                   name="test probe")
        device = Device("house", device_address)
        self.clock = Point("clock", "", device, "characterstring-value", 1)
        self.hold = Point("hold", "", device, "binary-value", 1)
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self._thread.start()
        self._call(self.client.start())

    def _call(self, coro: Any, timeout_s: float = 10.0) -> Any:
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout_s)

    def held(self) -> bool:
        """True while the device holds its simulation (False also when it does not answer)."""
        sample = self._call(self.client.read([self.hold], status=False))["hold"]
        return getattr(sample, "value", 0.0) == 1.0

    def time(self) -> str | None:
        sample = self._call(self.client.read([self.clock], status=False))["clock"]
        return getattr(sample, "value", None)

    def wait_held(self, timeout_s: float = 60.0, alive: Any = None) -> str:
        """Wait until the device holds; return its simulation time then."""
        import time as _time

        deadline = _time.monotonic() + timeout_s
        while not self.held():
            assert alive is None or alive(), "the device exited before its hold"
            assert _time.monotonic() < deadline, "the device did not hold"
            _time.sleep(0.05)
        return str(self.time())

    def release(self) -> None:
        """Write inactive to the hold point: the simulation goes on."""
        self._call(self.client.write_text(self.hold, "inactive"))

    def close(self) -> None:
        self.loop.call_soon_threadsafe(self.client.close)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(5)
