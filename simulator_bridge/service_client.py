"""The service controller: the bridge as a BMS gateway talking to the service over HTTP only.

At the control point of the interval starting at t (docs/architecture.md,
"Bridge <-> service"):

1. POST /v1/buildings/{id}/forecasts when one is due (hourly): 96 points from
   the weather file, each the interval ending at its timestamp;
2. POST /v1/buildings/{id}/decision with at=t and every unsent reading (the one
   that ended at t plus any left over from an outage; a backlog larger than one
   batch of <= 1000 first goes out oldest first by POST .../readings), and apply
   its supply_airflow_m3s (clipped to [0, 0.16]) for [t, t + 15 min). One request
   per interval: the service stores the readings, then decides (as POST
   .../readings and then GET .../decision?at=t would).

If any call of the step times out (default 2 s), cannot connect, answers with
an HTTP error or with a body the bridge cannot use, the step is decided by the
local on-off baseline ("local-baseline") and the remaining calls of the step
are skipped, so an outage costs at most one timeout per step. Unsent readings
stay buffered and go out with the posts of later steps: after a failed step the
bridge first probes with the newest reading alone (cheap during a long outage,
and the one the next decision needs), then sends the backlog oldest first. Every
control point is one retry, at the building's pace; the simulation never waits
for the service.
400/422 answers to readings mean the service rejects that data for good: those
readings are dropped and counted (`readings_rejected`); refused with the decision's
request, nothing was stored or decided, so the decision is then asked for alone
(GET .../decision). A re-posted reading is
answered 200 ("unchanged"; the service upserts by building and timestamp), so a
batch that went through but whose answer was lost is simply sent again.

At the end of the run (`close`) the bridge retries what is still unsent with
exponential backoff (0.25 s, doubling, at most 10 s apart) for up to
`flush_timeout_s` (default 60 s; an HTTP 401/403 ends it at once: waiting does
not fix a token). What is left after that goes to the spool
(`gateway.spool`, `<out>/unsent_readings.jsonl`), which the next run of
the same building sends first and `modnn-bridge replay` delivers on its own.
"""

from __future__ import annotations

import logging
import math
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, replace
from datetime import datetime, timedelta
from typing import Any

from gateway.client import Backoff, ServiceClient, ServiceError, decision_once_loaded
from gateway.spool import Spool

from .controllers import (
    CONTROLLERS,
    PREDICTION_LEADS,
    SOURCE_POLICY,
    SOURCE_SERVICE_FALLBACK,
    BaselineController,
    Decision,
    StepContext,
    clip_airflow,
)
from .weather import WeatherFile

__all__ = ["MAX_BATCH", "Backoff", "ReplayResult", "ServiceClient", "ServiceController", "ServiceError", "replay"]

logger = logging.getLogger(__name__)

MAX_BATCH = 1000  # readings per request (the service answers 413 past its limit)
_RETRYABLE_STATUS = {401, 403, 404, 408, 409, 423, 425, 429}  # plus every 5xx: keep the readings
_TRAINING_ACTIVE = {"queued", "running"}
_AUTH_STATUS = {401, 403}  # the final flush stops retrying at once: waiting does not fix a token


def _number(body: dict[str, Any], key: str) -> float:
    value = body.get(key)
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ServiceError("bad_response", f"decision: {key}={value!r} is not a finite number")
    return float(value)


class ServiceController:
    """Readings out, forecasts out, decisions in; the local baseline whenever the service fails."""

    def __init__(
        self,
        client: ServiceClient,
        *,
        weather: WeatherFile | None,
        baseline: BaselineController,
        batch_size: int = MAX_BATCH,
        forecast_every: timedelta = timedelta(hours=1),
        forecast_steps: int = 96,
        wait_for_training: bool = False,
        training_poll_s: float = 0.5,
        training_wait_max_s: float = 3600.0,
        flush_backoff: Backoff | None = None,
        spool: Spool | None = None,
        progress: Callable[[str], None] | None = None,
        sleep: Callable[[float], None] = time.sleep,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.client = client
        self.weather = weather
        self.baseline = baseline
        self.batch_size = max(1, min(MAX_BATCH, batch_size))
        self.forecast_every = forecast_every
        self.forecast_steps = forecast_steps
        self.wait_for_training = wait_for_training
        self.training_poll_s = training_poll_s
        self.training_wait_max_s = training_wait_max_s
        self.flush_backoff = flush_backoff or Backoff()
        self.spool = spool
        self.progress = progress or (lambda msg: logger.info("%s", msg))
        self._sleep = sleep
        self._clock = clock
        self.buffer: deque[dict[str, Any]] = deque()
        self.errors: Counter[str] = Counter()  # failed steps by kind of the first failure
        self.readings_sent = 0
        self.readings_rejected = 0
        self.readings_from_spool = 0  # taken from the spool at the start (sent first)
        self.readings_spooled = 0  # left unsent at the end and written to the spool
        self.flush_attempts = 0  # attempts of the final flush
        self._spool_lines: list[str] = []  # the spool lines taken into the buffer
        self.forecasts_sent = 0
        self.training_waits = 0
        self._next_forecast_at: datetime | None = None
        self._healthy = True  # False after a failed step: the next flush starts with a probe
        self._champion_pending = False  # a waited-for run succeeded: its champion may still be loading
        self.champion_waits = 0  # decisions asked again because the new champion was loading

    # -- Controller protocol -------------------------------------------------------------
    def on_reading(self, reading: dict[str, Any]) -> None:
        """Buffer the finished interval's reading; it goes out at the next control point."""
        self.buffer.append(reading)

    def decide(self, ctx: StepContext) -> Decision:
        """Post a due forecast, then the readings with the decision's request; baseline on any failure."""
        t0 = time.perf_counter()
        try:
            self._flush(keep=self.batch_size)  # a backlog past one batch: its oldest readings first
            if self._next_forecast_at is None or ctx.interval_start >= self._next_forecast_at:
                self._post_forecast(ctx.interval_start)
            body = self._post_decision(ctx.interval_start)
            if self._champion_pending:
                body = self._wait_for_the_champion(ctx, body)
            decision = self._decision(ctx, body)
        except ServiceError as exc:
            self._healthy = False
            self.errors[exc.kind] += 1
            logger.debug("step %s: %s", ctx.interval_start, exc)
            decision = self.baseline.decide(ctx, reason=f"service unavailable: {exc.kind}")
        return replace(decision, latency_ms=(time.perf_counter() - t0) * 1e3)

    def load_spool(self) -> int:
        """Put this building's spooled readings in front of the buffer (they go out first); return how many."""
        if self.spool is None:
            return 0
        entries = [e for e in self.spool.read() if e.building_id == self.client.building_id]
        if not entries:
            return 0
        self.buffer.extendleft(e.reading for e in reversed(entries))
        self._spool_lines = [e.line for e in entries]
        self.readings_from_spool = len(entries)
        self.progress(f"{len(entries)} unsent readings from {self.spool.path} go out first")
        return len(entries)

    def close(self) -> None:
        """Send what is left, retrying with backoff; spool what is still unsent; close the client."""
        try:
            self.flush_with_backoff()
        finally:
            try:
                self._write_spool()
            finally:
                self.client.close()

    def flush_with_backoff(self) -> None:
        """Send the buffer, retrying on failures with `flush_backoff` until it is empty or the budget is spent."""
        if not self.buffer:
            return
        deadline = self._clock() + self.flush_backoff.total_s
        for delay in self.flush_backoff.delays():
            self.flush_attempts += 1
            try:
                self._flush(probe_newest=False)
                return
            except ServiceError as exc:
                self._healthy = False
                remaining = deadline - self._clock()
                if exc.status in _AUTH_STATUS or remaining <= 0:
                    logger.warning(
                        "final flush attempt %d: %s; giving up with %d readings unsent",
                        self.flush_attempts, exc, len(self.buffer),
                    )
                    return
                wait = min(delay, remaining)
                logger.warning(
                    "final flush attempt %d: %s; %d readings unsent, retrying in %.2f s (%.0f s left)",
                    self.flush_attempts, exc, len(self.buffer), wait, remaining,
                )
                self._sleep(wait)

    def _write_spool(self) -> None:
        """Replace the spool lines taken at the start by what is still unsent, oldest first."""
        unsent = len(self.buffer)
        if self.spool is None:
            if unsent:
                logger.error("%d readings could not be sent to the service (no spool file: lost)", unsent)
            return
        if not unsent and not self._spool_lines:
            return
        try:
            self.spool.update(remove=self._spool_lines, append=(self.client.building_id, list(self.buffer)))
        except OSError as exc:
            logger.error("%d readings could not be sent to the service, nor spooled to %s: %s",
                         unsent, self.spool.path, exc)
            return
        self._spool_lines = []
        self.readings_spooled = unsent
        if unsent:
            logger.error("%d readings could not be sent to the service; spooled to %s", unsent, self.spool.path)

    def stats(self) -> dict[str, Any]:
        """Return the service-side counters for kpis.json."""
        return {
            "readings_sent": self.readings_sent,
            "readings_unsent": len(self.buffer),
            "readings_spooled": self.readings_spooled,
            "readings_from_spool": self.readings_from_spool,
            "spool": None if self.spool is None else str(self.spool.path),
            "final_flush_attempts": self.flush_attempts,
            "readings_rejected": self.readings_rejected,
            "forecasts_sent": self.forecasts_sent,
            "training_waits": self.training_waits,
            "champion_waits": self.champion_waits,
            "failed_steps_by_kind": dict(sorted(self.errors.items())),
        }

    # -- steps ----------------------------------------------------------------------------
    def _flush(self, probe_newest: bool = True, keep: int = 0) -> None:
        """POST the buffered readings until at most ``keep`` are left (they go with the decision)."""
        if self.buffer and not self._healthy:
            # After a failure, probe with one reading instead of re-serialising up to 1000 readings
            # every step of an outage. During the run the newest (the one the step's decision needs);
            # at the end, when no decision follows, the oldest, so the end delivers strictly in order.
            self._post_batch(1, newest=probe_newest)
        while len(self.buffer) > keep:
            self._post_batch(min(self.batch_size, len(self.buffer) - keep))

    def _post_batch(self, n: int, newest: bool = False) -> None:
        """POST the n oldest buffered readings (or the newest one) and drop them once accepted."""
        batch = [self.buffer[-1]] if newest else [self.buffer[i] for i in range(n)]
        try:
            body: dict[str, Any] | None = self.client.post_readings(batch)
        except ServiceError as exc:
            self._refused(exc, len(batch))
            body = None
        self._sent(len(batch), newest=newest, accepted=body is not None)
        if body is not None and self.wait_for_training:
            self._maybe_wait_for_training(body)

    def _post_decision(self, at: datetime) -> dict[str, Any]:
        """The decision for ``at``, asked for with the buffered readings (at most a batch, the ones
        ``_flush`` kept) in one request; refused readings are dropped and the decision asked for alone.
        A training run the readings report, waited for: the decision is asked for again (the one
        answered was made before the run)."""
        n = len(self.buffer)
        try:
            body = self.client.post_decision(at, list(self.buffer))
        except ServiceError as exc:
            if not n:
                raise
            self._refused(exc, n)
            self._sent(n, newest=False, accepted=False)
            return self.client.get_decision(at)
        self._sent(n, newest=False, accepted=True)
        if self.wait_for_training and self._maybe_wait_for_training(body):
            body = self.client.get_decision(at)
        return body

    def _refused(self, exc: ServiceError, n: int) -> None:
        """Re-raise a failure worth retrying (the readings stay buffered); log and count a refusal."""
        if exc.status == 413 and self.batch_size > 1:
            self.batch_size = max(1, self.batch_size // 2)  # the service's limit is lower
            logger.warning("readings batch too large, now %d per request", self.batch_size)
            raise exc
        if exc.status is None or exc.status >= 500 or exc.status in _RETRYABLE_STATUS:
            raise exc
        # 400/422: the service rejects this data for good; resending cannot help.
        logger.error("readings rejected, dropping %d: %s", n, exc)
        self.readings_rejected += n

    def _sent(self, n: int, *, newest: bool, accepted: bool) -> None:
        """Drop the n oldest buffered readings (or the newest one), delivered or refused for good."""
        if accepted:
            self.readings_sent += n
            self._healthy = True
        if newest:
            self.buffer.pop()
        else:
            for _ in range(n):
                self.buffer.popleft()

    def _post_forecast(self, issued_at: datetime) -> None:
        assert self.weather is not None, "forecasts need the weather file"
        self.client.post_forecast(issued_at, self.weather.forecast_points(issued_at, self.forecast_steps))
        self.forecasts_sent += 1
        every = self.forecast_every.total_seconds()
        # Next forecast on the hour grid, even if this one went out late (after an outage).
        day_start = issued_at.replace(hour=0, minute=0, second=0, microsecond=0)
        elapsed = (issued_at - day_start).total_seconds()
        self._next_forecast_at = day_start + timedelta(seconds=(elapsed // every + 1) * every)

    def _decision(self, ctx: StepContext, body: dict[str, Any]) -> Decision:
        airflow = clip_airflow(_number(body, "supply_airflow_m3s"))
        setpoint = _number(body, "setpoint_c") if body.get("setpoint_c") is not None else ctx.setpoint_c
        valid_until = body.get("valid_until")
        if isinstance(valid_until, str):
            try:
                until = datetime.fromisoformat(valid_until.replace("Z", "+00:00"))
            except ValueError:
                raise ServiceError("bad_response", f"decision: valid_until={valid_until!r}") from None
            if until.tzinfo is not None and until <= ctx.interval_start:
                raise ServiceError(
                    "stale_decision", f"decision valid until {valid_until}, step {ctx.interval_start}"
                )
        source = SOURCE_POLICY if body.get("source") == "policy" else SOURCE_SERVICE_FALLBACK
        reason = str(body.get("reason") or body.get("source") or "")
        plan = body.get("plan") if isinstance(body.get("plan"), list) else []
        predicted = tuple(_plan_value(plan, k - 1, "predicted_zone_temp_c") for k in PREDICTION_LEADS)
        return Decision(airflow, setpoint, source, reason, predicted_zone_temp_c=predicted if plan else (),
                        planned_power_w=_plan_value(plan, 0, "hvac_power_w"))

    def _maybe_wait_for_training(self, body: dict[str, Any]) -> bool:
        """Pause while the training run the readings answer reports is queued or running; whether it paused."""
        run = body.get("training_run")
        if not isinstance(run, dict) or run.get("status") not in _TRAINING_ACTIVE or run.get("id") is None:
            return False
        self.training_waits += 1
        run_id, status = run["id"], run["status"]
        self.progress(f"training run {run_id}: {status}; simulation paused")
        t0 = time.monotonic()
        while status in _TRAINING_ACTIVE:
            if time.monotonic() - t0 > self.training_wait_max_s:
                self.progress(
                    f"training run {run_id}: still {status} after {self.training_wait_max_s:.0f} s, resuming"
                )
                return True
            time.sleep(self.training_poll_s)
            try:
                new = self.client.get_training_run(run_id).get("status", status)
            except ServiceError as exc:
                logger.warning("polling training run %s: %s", run_id, exc)
                continue
            if new != status:
                self.progress(f"training run {run_id}: {new}")
            status = new
        self.progress(
            f"training run {run_id}: {status} after {time.monotonic() - t0:.1f} s; simulation resumed"
        )
        self._champion_pending = status == "succeeded"
        return True

    def _wait_for_the_champion(self, ctx: StepContext, body: dict[str, Any]) -> dict[str, Any]:
        """The pause for a run lasts until its champion serves (gateway.client.decision_once_loaded)."""
        body, again = decision_once_loaded(self.client, ctx.interval_start, body, sleep=self._sleep, clock=self._clock)
        self.champion_waits += again
        self._champion_pending = False
        return body


@dataclass(frozen=True)
class ReplayResult:
    """What `replay` did with a spool."""

    taken: int  # the building's readings found in the spool
    delivered: int  # accepted by the service (stored, or already stored: "unchanged")
    rejected: int  # refused for good (400/422), dropped
    unsent: int  # still in the spool
    other_buildings: int  # lines of other buildings, left as they were
    attempts: int


def replay(
    spool: Spool,
    client: ServiceClient,
    *,
    backoff: Backoff | None = None,
    batch_size: int = MAX_BATCH,
    sleep: Callable[[float], None] = time.sleep,
    clock: Callable[[], float] = time.monotonic,
) -> ReplayResult:
    """Send the spooled readings of the client's building, oldest first, retrying with backoff; keep the rest.

    The same path as the end of a run: the readings go through a `ServiceController`'s buffer and
    its final flush, then the spool keeps exactly what is still unsent (and every other building's lines).
    """
    controller = ServiceController(
        client, weather=None, baseline=BaselineController(), batch_size=batch_size,
        flush_backoff=backoff, spool=spool, progress=lambda msg: logger.info("%s", msg), sleep=sleep, clock=clock,
    )
    others = sum(1 for e in spool.read() if e.building_id != client.building_id)
    taken = controller.load_spool()
    controller.close()
    return ReplayResult(
        taken=taken,
        delivered=controller.readings_sent,
        rejected=controller.readings_rejected,
        unsent=len(controller.buffer),
        other_buildings=others,
        attempts=controller.flush_attempts,
    )


def _make_service_controller(cfg: Any) -> ServiceController:
    from .weather import read_epw, resolve_weather

    client = ServiceClient(cfg.service_url, cfg.building_id, cfg.token, timeout_s=cfg.timeout_s)
    spool_path = cfg.resolved_spool_path()
    controller = ServiceController(
        client,
        weather=read_epw(resolve_weather(cfg.weather)),
        baseline=BaselineController(cfg.deadband_c),
        batch_size=cfg.batch_size,
        wait_for_training=cfg.wait_for_training,
        training_wait_max_s=cfg.training_wait_max_s,
        flush_backoff=Backoff(total_s=cfg.flush_timeout_s),
        spool=None if spool_path is None else Spool(spool_path),
        progress=cfg.progress_message,
    )
    controller.load_spool()
    return controller


CONTROLLERS["service"] = _make_service_controller


def _plan_value(plan: list[Any], i: int, key: str) -> float | None:
    """A finite number of the plan's step ``i``, or None."""
    if i >= len(plan) or not isinstance(plan[i], dict):
        return None
    v = plan[i].get(key)
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) else None
