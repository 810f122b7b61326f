"""The gateway's interval loop: read the points, post the reading, ask for the decision, command the BMS.

At the end t of every 15-minute interval (the building's wall clock, or the device's simulated
clock):

1. the reading of [t - 15 min, t): "last" points read at t, "mean" points averaged over the
   interval's samples (at least half of them valid). A point that errors, reports fault or
   out-of-service, or reads outside its range makes the reading rejected: it is logged with the
   point and the reason and not posted (the service takes whole readings only, and the gateway
   never makes a value up);
2. the reading goes to the service; while the service is away it waits in the on-disk spool
   (gateway.spool) and the backlog is sent oldest first, before the newer reading,
   once the service answers (400/422: refused for good, logged and dropped);
3. ask for the decision for [t, t + 15 min) and write its commands at the configured priority;
   with an empty spool the reading and the decision are one request (POST .../decision), else
   GET .../decision after the backlog.
   The decision's ``valid_until`` is a lease: when it has passed without a new decision, or the
   service answers with its fallback (unless ``on_fallback = "write"``), the gateway writes null
   at its priority (relinquish) and the BMS's own control acts;
4. with a device clock, write t to the device's acknowledgement point (the simulation goes on).

On SIGTERM/SIGINT the gateway relinquishes its commands before it exits.
"""

from __future__ import annotations

import asyncio
import csv
import json
import logging
import math
import signal
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

from .bacnet import BacnetClient, PointError, Sample
from .client import ServiceClient, ServiceError, decision_once_loaded
from .config import COMMAND_FIELDS, GatewayConfig, Point
from .spool import Spool

logger = logging.getLogger(__name__)

STEP = timedelta(minutes=15)
_PERMANENT = {400, 422}  # the service refuses this data for good; anything else is worth retrying
_TRAINING = {"queued", "running"}
RECORD_COLUMNS = ("timestamp", "reading", "note", "buffered", "decision", "supply_airflow_m3s", "setpoint_c",
                  "valid_until", "action", "priority", "cost_ms")


def parse_time(text: str) -> datetime | None:
    """An ISO 8601 time with its offset, or None."""
    try:
        t = datetime.fromisoformat(text.strip().replace("Z", "+00:00"))
    except (ValueError, AttributeError):
        return None
    return t if t.tzinfo is not None else None


def on_grid(t: datetime) -> bool:
    """True when t is on the 15-minute grid (the service's readings timestamps)."""
    return t.second == 0 and t.microsecond == 0 and (t.astimezone(UTC).minute % 15 == 0)


@dataclass
class Stats:
    """Counters of a run (written as JSON by --stats)."""

    intervals: int = 0
    readings_posted: int = 0  # accepted by the service (directly or from the spool)
    readings_spooled: int = 0  # went to the spool because the service was away
    readings_rejected_points: int = 0  # not posted: a point errored or read out of range
    readings_rejected_service: int = 0  # refused by the service (400/422)
    decisions: dict[str, int] = field(default_factory=dict)  # policy / fallback / error kinds
    writes: int = 0  # intervals whose commands were written
    relinquishes: int = 0  # intervals relinquished
    holds: int = 0  # intervals without a decision inside a lease
    write_errors: int = 0
    training_waits: int = 0  # device clock: intervals held while the service trained
    cost_ms: list[float] = field(default_factory=list)  # per interval: from its tick to its last write
    parts_ms: dict[str, list[float]] = field(default_factory=dict)  # the same, by part (read, http, write)

    def summary(self, spooled_now: int) -> dict[str, Any]:
        costs = sorted(self.cost_ms)
        out: dict[str, Any] = {k: v for k, v in self.__dict__.items() if k not in ("cost_ms", "parts_ms")}
        out["readings_waiting_in_spool"] = spooled_now
        if costs:
            out["cost_ms_median"] = round(statistics.median(costs), 3)
            out["cost_ms_p99"] = round(costs[min(len(costs) - 1, math.ceil(0.99 * len(costs)) - 1)], 3)
            out["cost_ms_mean"] = round(sum(costs) / len(costs), 3)
            out["cost_ms_max"] = round(costs[-1], 3)
        for part, values in self.parts_ms.items():
            out[f"{part}_ms_median"] = round(statistics.median(values), 3)
        return out


class ServiceLink:
    """The HTTP side (blocking; the loop calls it in a worker thread): readings in order, decisions."""

    def __init__(self, cfg: GatewayConfig, client: ServiceClient | None = None) -> None:
        self.cfg = cfg
        self.client = client or ServiceClient(cfg.service_url, cfg.building_id, cfg.token, timeout_s=cfg.timeout_s)
        self.spool = Spool(cfg.spool)
        self.batch_size = cfg.batch_size
        self.stats: Stats | None = None
        self._away_since: str | None = None  # the reading time the service was first missed at
        self.training_run: dict[str, Any] | None = None  # reported by the latest readings answer

    def waiting(self) -> int:
        """Readings of this building in the spool."""
        if not self.spool.path.exists():
            return 0
        return sum(1 for e in self.spool.read() if e.building_id == self.cfg.building_id)

    def _post(self, readings: list[dict[str, Any]]) -> None:
        self._note_training_run(self.client.post_readings(readings))

    def _note_training_run(self, body: dict[str, Any]) -> None:
        run = body.get("training_run")
        if isinstance(run, dict) and run.get("status") in _TRAINING and run.get("id") is not None:
            self.training_run = run

    def _send_alone(self, reading: dict[str, Any], at: str,
                    send: Callable[[], dict[str, Any]]) -> tuple[str, dict[str, Any] | ServiceError | None]:
        """Send ``reading`` (the spool is empty) by ``send``: what became of it, and the answer (None if
        the service refused the reading, the ServiceError if it is away: the reading is spooled)."""
        stats = self.stats or Stats()
        try:
            body = send()
        except ServiceError as exc:
            if exc.status in _PERMANENT:
                stats.readings_rejected_service += 1
                logger.error("reading %s refused by the service, dropped: %s", reading["timestamp"], exc)
                return "refused", None
            self._away(at, exc)
            self.spool.append(self.cfg.building_id, [reading])
            stats.readings_spooled += 1
            return "buffered", exc
        self._note_training_run(body)
        stats.readings_posted += 1
        self._back(0)
        return "posted", body

    def deliver(self, reading: dict[str, Any] | None, at: str) -> str:
        """Post ``reading`` after whatever the spool holds, oldest first; return what became of it."""
        stats = self.stats or Stats()
        if reading is not None and not self.spool.path.exists():
            return self._send_alone(reading, at, lambda: self.client.post_readings([reading]))[0]
        if reading is not None:
            self.spool.append(self.cfg.building_id, [reading])
            stats.readings_spooled += 1
        elif not self.spool.path.exists():
            return "none"  # nothing to send, nothing learned about the service
        entries = [e for e in self.spool.read() if e.building_id == self.cfg.building_id]
        sent = 0
        first = entries[0].reading.get("timestamp") if entries else None
        while entries:
            batch = entries[: self.batch_size]
            try:
                self._post([e.reading for e in batch])
            except ServiceError as exc:
                if exc.status == 413 and self.batch_size > 1:
                    self.batch_size = max(1, self.batch_size // 2)
                    continue
                if exc.status in _PERMANENT and len(batch) > 1:
                    self.batch_size = 1  # find the refused one(s); the others go through
                    continue
                if exc.status in _PERMANENT:
                    stats.readings_rejected_service += 1
                    logger.error("buffered reading %s refused by the service, dropped: %s",
                                 batch[0].reading.get("timestamp"), exc)
                    self.spool.update(remove=[batch[0].line])
                    entries = entries[1:]
                    continue
                self._away(at, exc)
                return "buffered" if reading is not None else "none"
            self.spool.update(remove=[e.line for e in batch])
            stats.readings_posted += len(batch)
            sent += len(batch)
            entries = entries[len(batch):]
        self.batch_size = self.cfg.batch_size
        if sent:
            last = reading["timestamp"] if reading is not None else "?"
            logger.warning("delivered %d buffered readings in order (%s .. %s)", sent, first, last)
        self._back(sent)
        return "posted" if reading is not None else "none"

    def _away(self, at: str, exc: ServiceError) -> None:
        if self._away_since is None:
            self._away_since = at
            logger.warning("service unavailable at %s (%s): readings wait in %s", at, exc, self.spool.path)

    def _back(self, sent: int) -> None:
        if self._away_since is not None:
            logger.warning("service answers again (away since %s)", self._away_since)
            self._away_since = None

    def decide(self, at: datetime) -> dict[str, Any] | ServiceError:
        """The decision body for the interval starting at ``at``, or the ServiceError."""
        try:
            return self.client.get_decision(at)
        except ServiceError as exc:
            return exc

    def step(self, reading: dict[str, Any] | None, at: datetime) -> tuple[str, dict[str, Any] | ServiceError]:
        """One interval's HTTP work: deliver, (wait for training,) then decide (the decision sees the reading).

        The common interval (a reading, an empty spool) is ONE request: the reading with the decision's
        (POST .../decision). Else the spool and the reading go first (deliver), then GET .../decision;
        so too after a refused reading, or a training run waited for (the decision answered with the
        reading was made before the run)."""
        decision: dict[str, Any] | ServiceError | None = None
        if reading is not None and not self.spool.path.exists():
            delivered, decision = self._send_alone(reading, at.isoformat(),
                                                   lambda: self.client.post_decision(at, [reading]))
        else:
            delivered = self.deliver(reading, at.isoformat())
        waited = self.cfg.wait_for_training and self.training_run is not None
        if waited:
            waited = self.wait_for_training() == "succeeded"
        if decision is None or waited:
            decision = self.decide(at)
        if waited and isinstance(decision, dict):  # the pause lasts until the run's champion serves
            try:
                decision, _ = decision_once_loaded(self.client, at, decision)
            except ServiceError as exc:
                return delivered, exc
        return delivered, decision

    def wait_for_training(self, poll_s: float = 0.5) -> str:
        """Hold (the simulated clock waits for our acknowledgement) while the reported training run is
        active; return its last status."""
        run, self.training_run = self.training_run, None
        assert run is not None
        if self.stats is not None:
            self.stats.training_waits += 1
        run_id, status = run["id"], run["status"]
        logger.warning("training run %s is %s: the simulation waits", run_id, status)
        t0 = time.monotonic()
        while status in _TRAINING:
            if time.monotonic() - t0 > self.cfg.training_wait_max_s:
                logger.warning("training run %s still %s after %.0f s: going on", run_id, status,
                               self.cfg.training_wait_max_s)
                return status
            time.sleep(poll_s)
            try:
                status = self.client.get_training_run(run_id).get("status", status)
            except ServiceError as exc:
                logger.warning("polling training run %s: %s", run_id, exc)
        logger.warning("training run %s %s after %.1f s: the simulation goes on", run_id, status, time.monotonic() - t0)
        return status

    def close(self) -> None:
        """Close the connection pool."""
        self.client.close()


class WallClock:
    """The building's 15-minute grid in real time; "mean" points are sampled every sample_s."""

    def __init__(self, tz: Any, now: Callable[[], float] = time.time,
                 sleep: Callable[[float], Any] = asyncio.sleep) -> None:
        self.tz = tz
        self.now = now
        self.sleep = sleep

    def time(self) -> datetime:
        return datetime.fromtimestamp(self.now(), self.tz)

    def next_boundary(self, after: datetime) -> datetime:
        """The first grid time strictly after ``after``."""
        base = after.astimezone(UTC).replace(second=0, microsecond=0)
        base -= timedelta(minutes=base.minute % 15)
        while base <= after:
            base += STEP
        return base.astimezone(self.tz)


class Gateway:
    """The run loop: one interval at a time, on the configured clock."""

    def __init__(self, cfg: GatewayConfig, *, bacnet: BacnetClient | None = None, link: ServiceLink | None = None,
                 clock: WallClock | None = None) -> None:
        self.cfg = cfg
        self.bacnet = bacnet or BacnetClient(cfg.bacnet_address, cfg.device_instance,
                                             timeout_s=cfg.bacnet_timeout_s, retries=cfg.bacnet_retries)
        self.link = link or ServiceLink(cfg)
        self.stats = Stats()
        self.link.stats = self.stats
        self.clock = clock or WallClock(cfg.timezone)
        self.stop = asyncio.Event()
        self.lease_until: datetime | None = None
        self.commanding = False  # True while our priority holds values (as far as we know)
        self.last_tick: datetime | None = None
        self.samples: dict[str, list[tuple[datetime, Sample | PointError]]] = {}
        self.units_checked: set[str] = set()
        self.units_errors: dict[str, PointError] = {}
        self._record: Any = None
        self._record_writer: Any = None

    # -- lifecycle ---------------------------------------------------------------------
    async def run(self, max_intervals: int | None = None) -> Stats:
        """Run until stopped (or max_intervals); relinquish on the way out."""
        await self.bacnet.start()
        if self.cfg.record is not None:
            self.cfg.record.parent.mkdir(parents=True, exist_ok=True)
            new = not self.cfg.record.exists()
            self._record = open(self.cfg.record, "a", newline="")
            self._record_writer = csv.writer(self._record, lineterminator="\n")
            if new:
                self._record_writer.writerow(RECORD_COLUMNS)
        waiting = await asyncio.to_thread(self.link.waiting)
        logger.info("gateway for building %s: %d points, %s clock, priority %d, %d readings waiting in %s",
                    self.cfg.building_id, len(self.cfg.all_points()), self.cfg.clock_source, self.cfg.priority,
                    waiting, self.cfg.spool)
        try:
            while not self.stop.is_set():
                t = await self._until_stopped(
                    self._next_device_tick() if self.cfg.clock_source == "device" else self._next_wall_tick())
                if t is None:
                    break
                await self.interval(t)
                if max_intervals is not None and self.stats.intervals >= max_intervals:
                    break
        finally:
            await self._shutdown()
        return self.stats

    async def _shutdown(self) -> None:
        if self.commanding:
            logger.info("stopping: relinquishing priority %d", self.cfg.priority)
            await self._relinquish(None, "the gateway stops")
        if self._record is not None:
            self._record.close()
        self.link.close()
        self.bacnet.close()

    async def _until_stopped(self, wait: Any) -> datetime | None:
        """Await the next tick unless a stop comes first (a pending BACnet read is then cancelled)."""
        tick = asyncio.ensure_future(wait)
        stopper = asyncio.ensure_future(self.stop.wait())
        done, _ = await asyncio.wait({tick, stopper}, return_when=asyncio.FIRST_COMPLETED)
        stopper.cancel()
        if tick not in done:
            tick.cancel()
            return None
        return tick.result()

    # -- clocks ------------------------------------------------------------------------
    async def _wait(self, seconds: float) -> bool:
        """Sleep unless stopped first; True when stopped."""
        try:
            await asyncio.wait_for(self.stop.wait(), timeout=max(0.0, seconds))
            return True
        except TimeoutError:
            return False

    async def _next_device_tick(self) -> datetime | None:
        """Poll the device's simulated time until it moves on; None when stopped."""
        point = self.cfg.clock_point
        assert point is not None
        delay = 0.002
        if self.last_tick is not None and await self._wait(delay):  # the device needs a moment after our ack
            return None
        while not self.stop.is_set():
            try:
                sample = (await self.bacnet.read([point], status=False))[point.key]
            except PointError as exc:  # pragma: no cover - read() returns errors, never raises
                sample = exc
            if isinstance(sample, Sample):
                t = parse_time(str(sample.value))
                if t is not None and t != self.last_tick:
                    if self.last_tick is not None and t < self.last_tick:
                        logger.warning("the device's clock went back from %s to %s (device restarted?); following it",
                                       self.last_tick.isoformat(), t.isoformat())
                    return t
                wait = delay
                delay = min(self.cfg.poll_max_s, delay * 2)
            else:
                wait = self.cfg.poll_max_s  # the device is away: it was logged once
            if await self._wait(wait):
                return None
        return None

    async def _next_wall_tick(self) -> datetime | None:
        """Sample the "mean" points every sample_s until the next grid time; None when stopped."""
        now = self.clock.time()
        end = self.clock.next_boundary(now)
        start = end - STEP
        mean_points = [p for p in self.cfg.readings.values() if p.sample == "mean"]
        step = timedelta(seconds=self.cfg.sample_s)
        k = 1
        while True:
            due = start + k * step
            if due >= end:
                break
            now = self.clock.time()
            if due < now:  # started (or came back) after this sample's time: no sample for it
                k += 1
                continue
            if due > now:
                if await self._sleep_until(due):
                    return None
            if self.clock.time() < end and mean_points:
                self._add_samples(due, await self.bacnet.read(mean_points))
            k += 1
        if await self._sleep_until(end):
            return None
        return end

    async def _sleep_until(self, t: datetime) -> bool:
        while True:
            left = (t - self.clock.time()).total_seconds()
            if left <= 0:
                return self.stop.is_set()
            if self.clock.sleep is asyncio.sleep:
                if await self._wait(left):
                    return True
            else:
                await self.clock.sleep(left)
                if self.stop.is_set():
                    return True

    def _add_samples(self, t: datetime, values: dict[str, Sample | PointError]) -> None:
        for key, v in values.items():
            self.samples.setdefault(key, []).append((t, v))

    # -- one interval --------------------------------------------------------------------
    async def interval(self, t: datetime) -> None:
        """Handle the interval ending at t: reading, decision, commands, acknowledgement."""
        t0 = time.perf_counter()
        self.stats.intervals += 1
        previous, self.last_tick = self.last_tick, t
        await self._check_units()
        reading, note = await self._reading(t, previous)
        if reading is None:
            self.stats.readings_rejected_points += 1
            logger.warning("reading %s not posted: %s", t.isoformat(), note)
        t1 = time.perf_counter()
        delivered, body = await asyncio.to_thread(self.link.step, reading, t)
        t2 = time.perf_counter()
        action, decision, airflow, setpoint, until = await self._apply(t, body)
        if self.cfg.ack_point is not None:
            try:
                await self.bacnet.write_text(self.cfg.ack_point, t.isoformat())
            except PointError as exc:
                logger.warning("acknowledging %s on %s failed: %s", t.isoformat(), self.cfg.ack_point.label, exc)
        t3 = time.perf_counter()
        cost = (t3 - t0) * 1e3
        self.stats.cost_ms.append(cost)
        for part, ms in (("bacnet_read", t1 - t0), ("http", t2 - t1), ("bacnet_write", t3 - t2)):
            self.stats.parts_ms.setdefault(part, []).append(ms * 1e3)
        if self._record_writer is not None:
            waiting = await asyncio.to_thread(self.link.waiting) if delivered == "buffered" else 0
            self._record_writer.writerow([
                t.isoformat(), "rejected" if reading is None else delivered, "" if reading is not None else note,
                waiting, decision, "" if airflow is None else airflow, "" if setpoint is None else setpoint,
                "" if until is None else until.isoformat(), action, self.cfg.priority, round(cost, 3)])
            self._record.flush()

    async def _check_units(self) -> None:
        """Once per device: the analog points' units property against the configured units."""
        todo = [p for p in self.cfg.all_points() if p.units and p.device.name not in self.units_checked
                and not self.bacnet.is_down(p.device)]
        if not todo:
            return
        for device in {p.device.name for p in todo}:
            points = [p for p in todo if p.device.name == device]
            answered = False
            for p in points:
                try:
                    units = str(await self.bacnet.read_property(p, "units"))
                except PointError as exc:
                    if exc.kind == "timeout":
                        break
                    answered = True  # no units property: nothing to compare
                    continue
                answered = True
                if units != p.units:
                    err = PointError("units", f"{p.label}: the device says {units}, the configuration {p.units}")
                    self.units_errors[p.key] = err
                    logger.error("%s", err)
            if answered:
                self.units_checked.add(device)

    async def _reading(self, t: datetime, previous: datetime | None) -> tuple[dict[str, Any] | None, str]:
        """Read the points at t and build the reading of the interval ending at t (or say why not)."""
        points = list(self.cfg.readings.values())
        values = await self.bacnet.read(points)
        start = t - STEP
        device_clock = self.cfg.clock_source == "device"
        expected = 1 if device_clock else max(1, round(STEP.total_seconds() / self.cfg.sample_s))
        reading: dict[str, Any] = {"timestamp": t.isoformat()}
        problems: list[str] = []
        for p in points:
            v = self.units_errors.get(p.key) or values[p.key]
            if p.sample == "last" or device_clock:
                samples = [v]
            else:
                samples = [s for ts, s in self.samples.get(p.key, []) if start < ts < t] + [v]
            good = [s.value for s in samples if isinstance(s, Sample)]
            if p.sample == "last" or device_clock:
                if not isinstance(v, Sample):
                    problems.append(str(v))
                    continue
                reading[p.field] = float(v.value)
            else:
                if len(good) * 2 < expected:
                    errors = [s for s in samples if isinstance(s, PointError)]
                    why = f"; last error: {errors[-1]}" if errors else " (the gateway started mid-interval?)"
                    problems.append(f"{p.label}: {len(good)} of {expected} samples valid{why}")
                    continue
                reading[p.field] = float(sum(good)) / len(good)  # type: ignore[arg-type]
        self.samples = {k: [(ts, s) for ts, s in v if ts > t] for k, v in self.samples.items()}
        if not on_grid(t):
            problems.append(f"{t.isoformat()} is not on the 15-minute grid")
        if problems:
            return None, "; ".join(problems)
        return reading, ""

    async def _apply(self, t: datetime, body: dict[str, Any] | ServiceError
                     ) -> tuple[str, str, float | None, float | None, datetime | None]:
        """Write or relinquish the commands for [t, t + 15 min); return what was done."""
        why = ""
        if isinstance(body, ServiceError):
            decision, why = f"error:{body.kind}", f"no decision ({body})"
        else:
            source = str(body.get("source"))
            decision = source
            until = parse_time(str(body.get("valid_until", "")))
            until = None if until is None else until.astimezone(t.tzinfo)  # logged in the building's time
            airflow, setpoint = body.get("supply_airflow_m3s"), body.get("setpoint_c")
            numbers_ok = all(isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)
                             for x in (airflow, setpoint) if x is not None) and airflow is not None
            if until is None or until <= t or not numbers_ok:
                decision, why = "error:bad_decision", f"unusable decision (valid_until {body.get('valid_until')!r})"
            elif source == "policy" or self.cfg.on_fallback == "write":
                self.stats.decisions[source] = self.stats.decisions.get(source, 0) + 1
                values = {"supply_airflow_m3s": float(airflow), "setpoint_c": None if setpoint is None else float(setpoint)}
                ok = await self._write(t, values, f"{source}: {body.get('reason', '')}")
                if ok:
                    self.lease_until = until
                return "write", decision, values["supply_airflow_m3s"], values["setpoint_c"], until
            else:
                self.stats.decisions[source] = self.stats.decisions.get(source, 0) + 1
                self.lease_until = None
                await self._relinquish(t, f"the service answered its fallback ({body.get('reason', '')})")
                return "relinquish", decision, None, None, until
        self.stats.decisions[decision] = self.stats.decisions.get(decision, 0) + 1
        if self.lease_until is not None and t < self.lease_until:
            self.stats.holds += 1
            logger.warning("%s at %s: keeping the commands until the lease ends at %s", why, t.isoformat(),
                           self.lease_until.isoformat())
            return "hold", decision, None, None, self.lease_until
        ended = f"; lease ended {self.lease_until.isoformat()}" if self.lease_until is not None else ""
        self.lease_until = None
        await self._relinquish(t, why + ended)
        return "relinquish", decision, None, None, None

    async def _write(self, t: datetime, values: dict[str, float | None], why: str) -> bool:
        points = [(p, min(p.high, max(p.low, float(v)))) for f in COMMAND_FIELDS
                  if (p := self.cfg.commands.get(f)) is not None and (v := values.get(f)) is not None]
        ok = await self._command_all([(p, v) for p, v in points], "writing")
        self.stats.writes += 1
        if ok and not self.commanding:
            logger.warning("commanding at priority %d from %s (%s)", self.cfg.priority, t.isoformat(), why.strip())
        self.commanding = self.commanding or ok
        return ok

    async def _command_all(self, commands: list[tuple[Point, float | None]], verb: str) -> bool:
        """Write every command at our priority, concurrently (one device answers them in turn).

        A value is never written to a point whose units are not the configured ones (null is).
        """

        async def one(point: Point, value: float | None) -> None:
            if value is not None and point.key in self.units_errors:
                raise self.units_errors[point.key]
            await self.bacnet.command(point, value, self.cfg.priority)

        results = await asyncio.gather(*(one(p, v) for p, v in commands), return_exceptions=True)
        ok = True
        for (point, value), result in zip(commands, results, strict=True):
            if isinstance(result, PointError):
                ok = False
                self.stats.write_errors += 1
                shown = "null" if value is None else f"{value:g}"
                logger.warning("%s %s = %s at priority %d failed: %s", verb, point.label, shown, self.cfg.priority,
                               result)
            elif isinstance(result, BaseException):
                raise result
        return ok

    async def _relinquish(self, t: datetime | None, why: str) -> None:
        commands = [(p, None) for p in self.cfg.commands.values()]
        if t is None:  # exiting: skip devices that are away instead of waiting for each
            away = [p for p, _ in commands if self.bacnet.is_down(p.device)]
            for p in away:
                logger.warning("cannot relinquish %s: the device is not answering", p.label)
            commands = [(p, v) for p, v in commands if p not in away]
        ok = await self._command_all(commands, "relinquishing") and len(commands) == len(self.cfg.commands)
        if t is not None:
            self.stats.relinquishes += 1
        if self.commanding and ok:
            logger.warning("relinquished priority %d at %s: %s", self.cfg.priority,
                           "exit" if t is None else t.isoformat(), why)
        if ok:
            self.commanding = False


def install_signal_handlers(gateway: Gateway) -> None:
    """SIGTERM/SIGINT stop the loop (it relinquishes, then exits)."""
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        try:
            loop.add_signal_handler(sig, gateway.stop.set)
        except (NotImplementedError, RuntimeError):  # pragma: no cover - not the main thread
            pass


def write_stats(path: Path, gateway: Gateway) -> None:
    """The run's counters and per-interval cost as JSON."""
    waiting = gateway.link.waiting()
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(gateway.stats.summary(waiting), indent=2))
