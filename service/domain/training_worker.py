"""Execute one claimed training run: ``python -m service.domain.training_worker <run_id> --owner <lease owner>``.

Runs in a child process of the worker (:mod:`service.domain.worker`), so a crash, an OOM kill or
a hang in torch cannot take the API or the scheduler down; the parent renews the lease and
enforces ``training_timeout_s``. The settings arrive as JSON on stdin (the parent's own object,
which tests and ``create_app`` may have built without the environment).

Stages, written to the run's ``progress`` (throttled to one write per 0.5 s within a stage):
``loading`` -> ``training <kind>`` (epoch, train/val loss, per kind) -> ``evaluating`` (the
champion's MAE on this run's test windows) -> ``gating`` -> ``training policy`` (the control
law on the version to promote) -> ``promoting`` (one transaction: new versions, statuses,
champion swap, audit rows, run succeeded). Any error marks the run failed with a readable
message and leaves the champion as it was.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import logging
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import datetime
from typing import Any
from zoneinfo import ZoneInfo

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from service.config import Settings
from service.domain import buildings as buildings_domain
from service.domain import registry, training
from service.domain.frames import frame_for_building
from service.ml import shards
from service.ml.data import NUMERIC_COLUMNS, DataError, ReadingsFrame, time_split, window_starts
from service.ml.gate import GateThresholds, evaluate_gate
from service.ml.metrics import CheckRecord, accuracy
from service.ml.train import TrainConfig, TrainedModel, load_checkpoint, train_and_evaluate
from service.ml.train import actuator_cooling_w as ml_actuator_cooling_w
from service.storage.base import utcnow
from service.storage.db import make_engine, make_sessionmaker
from service.storage.models import Building, ModelVersion, Reading, TrainingRun

logger = logging.getLogger(__name__)

PROGRESS_MIN_INTERVAL_S = 0.5  # at most two progress writes a second (a stage change always writes)
STARTUP_CPU_S: float | None = None  # the child's CPU seconds when main() began (set there)


class LeaseLost(RuntimeError):
    """The run is no longer this worker's (re-queued after a lease expiry, or the parent is gone)."""


# --- inputs -------------------------------------------------------------------------------------------


def train_config(settings: Settings) -> TrainConfig:
    """Return the TrainConfig of a run: defaults, then ``training_config``, then the epoch/time caps."""
    values: dict[str, Any] = dict(settings.training_config)
    if settings.training_max_epochs is not None:
        values["max_epochs"] = settings.training_max_epochs
    if settings.training_max_seconds is not None:
        values["max_train_seconds"] = settings.training_max_seconds
    return TrainConfig.from_dict(values)


def actuator_cooling_w(building: Building, frame: ReadingsFrame, cfg: TrainConfig) -> float:
    """The building's air system at full airflow (train.actuator_cooling_w): where the gate's checks beyond
    the data may move u, so a model is checked wherever a controller may command."""
    return ml_actuator_cooling_w(frame, cfg, airflow_max_m3s=building.hvac_airflow_max_m3s,
                                 supply_temp_c=building.hvac_supply_air_temp_c,
                                 upper_c=building.comfort_unoccupied_upper_c)


def policy_config(building: Building, settings: Settings) -> Any:
    """Return the PolicyConfig of a building: its comfort band, peak window and air system, then settings."""
    from service.ml.policy import PolicyConfig

    known = {f.name for f in dataclasses.fields(PolicyConfig)}
    values: dict[str, Any] = {
        "occupied_upper_c": building.comfort_occupied_upper_c,
        "unoccupied_upper_c": building.comfort_unoccupied_upper_c,
        "lower_c": building.comfort_occupied_lower_c,
        "peak_start_h": building.peak_start.hour + building.peak_start.minute / 60,
        "peak_end_h": building.peak_end.hour + building.peak_end.minute / 60,
        "supply_temp_c": building.hvac_supply_air_temp_c,
        "airflow_max_m3s": building.hvac_airflow_max_m3s,
    }
    if settings.policy_max_epochs is not None:
        values["epochs"] = settings.policy_max_epochs
    if settings.policy_max_seconds is not None:
        values["max_train_seconds"] = settings.policy_max_seconds
    values = {k: v for k, v in values.items() if k in known}  # the building-derived fields it knows
    values.update(settings.policy_config)  # explicit settings: an unknown field is an error
    return PolicyConfig.from_dict(values)


def load_readings(
    session: Session, *, building: Building, start: datetime | None, end: datetime | None
) -> Sequence[Reading]:
    """Return the building's readings with ``start <= ts <= end`` (both optional), by time."""
    stmt = select(Reading).where(Reading.building_id == building.id)
    if start is not None:
        stmt = stmt.where(Reading.ts >= start)
    if end is not None:
        stmt = stmt.where(Reading.ts <= end)
    return session.scalars(stmt.order_by(Reading.ts)).all()


def frame_of(rows: Sequence[Reading], timezone: str) -> ReadingsFrame:
    """Build the model's frame from stored readings, on the building's local clock (per-row UTC offset)."""
    if not rows:
        raise DataError("no readings in the run's data window")
    return frame_for_building(rows, ZoneInfo(timezone))


def data_digest(rows: Sequence[Reading]) -> str:
    """Return the sha256 hex of the readings: one line per reading, UTC ISO time then the values (repr)."""
    h = hashlib.sha256()
    for r in rows:
        values = ",".join(repr(float(getattr(r, c))) for c in NUMERIC_COLUMNS)
        h.update(f"{r.ts.isoformat()},{values}\n".encode())
    return h.hexdigest()


# --- the champion comparison ----------------------------------------------------------------------------


def champion_mae_c(champion: TrainedModel, candidate: TrainedModel, frame: ReadingsFrame) -> float:
    """Return the champion's test MAE (degC) on the candidate's test windows of ``frame``.

    The windows are the candidate's (its time split and test stride) with the champion's own
    history/horizon lengths, so with the same architecture they are exactly the windows the
    candidate's ``mae_c`` was computed on.
    """
    cfg = candidate.config
    split = time_split(frame, cfg.test_fraction, cfg.val_fraction)
    mc = champion.model_config
    rows = window_starts(frame, mc.history_steps, mc.horizon_steps, split.test_start, len(frame), cfg.test_stride)
    if len(rows) == 0:
        raise DataError("no complete test window for the champion's history and horizon")
    w = champion.windows(frame, rows)
    return accuracy(champion.predict_windows(w), champion.scalers.t_inv(w.target))["mae_c"]


def gate_thresholds(settings: Settings) -> GateThresholds:
    """Return the gate limits of the settings (TRV stays exactly 0)."""
    return GateThresholds(
        trv_max_ch=0.0,
        mmd_max=settings.gate_mmd_max,
        mae_max_c=settings.gate_mae_max_c,
        champion_margin_c=settings.gate_champion_margin_c,
    )


def gate_report(
    tm: TrainedModel,
    frame: ReadingsFrame,
    settings: Settings,
    champion: tuple[int, TrainedModel] | None,
    champion_error: str | None = None,
) -> dict[str, Any]:
    """Return the gate report (dict) of a trained model, comparing with the champion when there is one."""
    th = gate_thresholds(settings)
    if champion is None and champion_error is None:
        report = evaluate_gate(tm.metrics, th).to_dict()
        report["champion_version"] = None
        return report
    mae: float | None = None
    error = champion_error
    if champion is not None:
        try:
            mae = champion_mae_c(champion[1], tm, frame)
        except Exception as exc:  # a champion that cannot predict this window cannot vouch for anything
            error = f"the champion could not be evaluated on this test window: {type(exc).__name__}: {exc}"
    if mae is not None and math.isfinite(mae):
        report = evaluate_gate(tm.metrics, th, champion_mae=mae).to_dict()
    else:
        report = evaluate_gate(tm.metrics, th).to_dict()
        report["checks"] = [c for c in report["checks"] if c["name"] != "champion_mae"]
        reason = error or "the champion's MAE on this test window is not finite"
        report["checks"].append(CheckRecord("champion_mae", None, None, False, reason).to_dict())
        report["passed"] = False
    report["champion_version"] = champion[0] if champion is not None else None
    report["champion_mae_c"] = mae
    return report


def artifact_check(report: dict[str, Any], artifact: bytes) -> dict[str, Any]:
    """Fail the gate report of a version whose artifact does not rebuild a finite model.

    The metrics may have been computed before the weights went bad (or the bytes are wrong): what
    the registry stores must be what the decision endpoint can load, or it is never promoted.
    """
    try:
        load_checkpoint(artifact)
    except Exception as exc:
        check = CheckRecord("artifact", None, None, False, f"the stored artifact does not load: {exc}").to_dict()
        return {**report, "checks": [*report["checks"], check], "passed": False}
    return report


def _check_policy_artifact(data: bytes) -> None:
    """Raise if a control law's artifact does not load (non-finite weights, a frozen model that does not rebuild)."""
    from service.ml.policy import load_policy

    load_policy(data)


# --- progress -----------------------------------------------------------------------------------------------


class ProgressWriter:
    """Writes the run's progress (throttled) and notices a lost lease or a vanished parent."""

    def __init__(self, sm: sessionmaker[Session], run_id: str, owner: str, parent_pid: int | None) -> None:
        self.sm, self.run_id, self.owner, self.parent_pid = sm, run_id, owner, parent_pid
        self.state: dict[str, Any] = {}
        self._last_write = 0.0
        self.stage_seconds: dict[str, float] = {}  # wall seconds per stage name (summed), for the result
        self._stage_start: tuple[str, float] | None = None

    def stage(self, stage: str, **fields: Any) -> None:
        """Enter a stage (always written)."""
        self.end_stage()
        self._stage_start = (stage, time.monotonic())
        self.state = {"stage": stage, **fields}
        self._write(force=True)

    def end_stage(self) -> None:
        """Add the current stage's time to ``stage_seconds`` (the next stage() also does)."""
        if self._stage_start is not None:
            name, t0 = self._stage_start
            self.stage_seconds[name] = round(self.stage_seconds.get(name, 0.0) + time.monotonic() - t0, 2)
            self._stage_start = None

    def epoch(self, epoch: int, train_loss: float, val_loss: float) -> None:
        """Record an epoch of the current stage (written at most every PROGRESS_MIN_INTERVAL_S)."""
        self.state.update(epoch=epoch, train_loss=_finite(train_loss), val_loss=_finite(val_loss))
        self._write(force=False)

    def _write(self, force: bool) -> None:
        if self.parent_pid is not None and os.getppid() != self.parent_pid:
            raise LeaseLost("the supervising worker process is gone")
        now = time.monotonic()
        if not force and now - self._last_write < PROGRESS_MIN_INTERVAL_S:
            return
        self._last_write = now
        with self.sm() as session:
            ok = training.write_progress(
                session, run_id=self.run_id, owner=self.owner, progress={**self.state, "updated_at": utcnow().isoformat()}
            )
        if not ok:
            raise LeaseLost(f"training run {self.run_id} is no longer held by {self.owner}")


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


# --- the run -------------------------------------------------------------------------------------------------


@dataclass
class Trained:
    """One trained kind of a run, before it is stored."""

    kind: str
    model: TrainedModel
    gate: dict[str, Any]
    artifact: bytes
    policy_artifact: bytes | None = None
    policy_metrics: dict[str, Any] | None = None
    status_reason: str | None = None


def train_policy(tm: TrainedModel, frame: ReadingsFrame, building: Building, settings: Settings,
                 progress: Callable[[int, float, float], None] | None = None,
                 init: bytes | None = None) -> tuple[bytes, dict[str, Any]]:
    """Train the control law on the frozen model; return its artifact and offline evaluation.

    ``init``: the champion's control law (artifact bytes), fine-tuned when the model was warm-started
    from the champion (same input scaling); one that does not load is ignored.
    """
    from service.ml.policy import load_policy
    from service.ml.policy import train_policy as _train

    t0 = time.monotonic()
    start = None
    if init is not None and tm.metrics.get("warm_start"):
        try:
            start = load_policy(init)
        except Exception:  # a fresh control law is always possible
            logger.warning("the champion's control law does not load; training one afresh", exc_info=True)
    tp = _train(tm, frame, policy_config(building, settings), progress=progress, init=start)
    t1 = time.monotonic()
    evaluation = dict(tp.evaluation)
    evaluation["optimality_gap"] = policy_optimality_gap(tp, frame, building)
    evaluation["seconds"] = {**evaluation.get("seconds", {}), "total": round(t1 - t0, 2),
                             "optimality_gap": round(time.monotonic() - t1, 2)}
    return tp.to_bytes(), _jsonable(evaluation)


def policy_optimality_gap(tp: Any, frame: ReadingsFrame, building: Building) -> dict[str, Any]:
    """The control law's plans against the exact MPC's under the building's control settings (test days);
    a failure is logged and reported, never fails the run."""
    from service.control.mpc import MpcWeights
    from service.ml.mpc_planner import optimality_gap

    c = buildings_domain.control_of(building)
    weights = MpcWeights(comfort_weight=c.comfort_weight, demand_weight=c.demand_weight,
                         comfort_margin_c=c.comfort_margin_c, cop=tp.config.cop)
    try:
        return optimality_gap(tp, frame, weights)
    except Exception as exc:  # an evaluation, not a gate
        logger.exception("optimality gap of the control law failed")
        return {"windows": 0, "note": f"{type(exc).__name__}: {exc}"}


def execute(sm: sessionmaker[Session], *, run_id: str, owner: str, settings: Settings,
            parent_pid: int | None = None) -> str:
    """Execute a claimed run to its end; return its final status ("succeeded" or "failed")."""
    progress = ProgressWriter(sm, run_id, owner, parent_pid)
    try:
        return _execute(sm, run_id=run_id, owner=owner, settings=settings, progress=progress)
    except LeaseLost as exc:
        logger.warning("training run %s abandoned: %s", run_id, exc)
        return "abandoned"
    except Exception as exc:
        logger.exception("training run %s failed", run_id)
        with sm() as session:
            training.fail(session, run_id=run_id, owner=owner, error=readable_error(exc))
        return "failed"


def readable_error(exc: BaseException) -> str:
    """Return a one-line description of a training error for the run's ``error``."""
    if isinstance(exc, DataError):
        return f"not enough usable readings: {exc}"
    return f"{type(exc).__name__}: {exc}"


def _execute(sm: sessionmaker[Session], *, run_id: str, owner: str, settings: Settings,
             progress: ProgressWriter) -> str:
    started = time.monotonic()
    progress.stage("loading")
    with sm() as session:
        run = training.get(session, run_id=run_id)
        if run.status != "running" or run.lease_owner != owner:
            raise LeaseLost(f"training run {run_id} is {run.status}, held by {run.lease_owner}")
        building = session.get(Building, run.building_id)
        assert building is not None, "the run's building vanished (foreign key with cascade)"
        session.expunge(building)
        rows = load_readings(session, building=building, start=run.data_start, end=run.data_end)
        kinds = list(run.kinds)
        champion_row = registry.get_champion(session, building_id=building.id)
        champion_bytes = (champion_row.version, champion_row.artifact) if champion_row is not None else None
        champion_policy = champion_row.policy_artifact if champion_row is not None else None
    frame = frame_of(rows, building.timezone)
    digest = data_digest(rows)
    data_start, data_end = rows[0].ts, rows[-1].ts
    cfg = train_config(settings)
    if cfg.actuator_max_cooling_w is None:
        cfg = dataclasses.replace(cfg, actuator_max_cooling_w=actuator_cooling_w(building, frame, cfg))
    champion: tuple[int, TrainedModel] | None = None
    champion_error: str | None = None
    if champion_bytes is not None:
        try:
            champion = (champion_bytes[0], load_checkpoint(champion_bytes[1]))
        except Exception as exc:
            champion_error = f"the champion v{champion_bytes[0]} does not load: {exc}"

    # The run's batches of windows in cfg.shard_threads threads (service.ml.shards): its gate, its
    # evaluation on the champion and the control law's set-up included.
    with shards.threads(cfg.shard_threads):
        trained: list[Trained] = []
        for kind in kinds:
            progress.stage(f"training {kind}", kind=kind, max_epochs=cfg.max_epochs)
            # Fine-tuned from the champion when it is of this kind and architecture (TrainConfig.warm_start).
            tm = train_and_evaluate(frame, kind, cfg, progress=progress.epoch,
                                    init=champion[1] if champion is not None else None)
            progress.stage("evaluating", kind=kind)
            report = gate_report(tm, frame, settings, champion, champion_error)
            artifact = tm.to_bytes()
            trained.append(Trained(kind=kind, model=tm, gate=artifact_check(report, artifact), artifact=artifact))

        progress.stage("gating")
        chosen = registry.choose_promotion(
            [registry.Candidate(key=i, kind=t.kind, gate_passed=bool(t.gate["passed"]), mae_c=t.model.metrics.get("mae_c"))
             for i, t in enumerate(trained)]
        )
        for t in trained:
            if not t.gate["passed"]:
                names = ", ".join(c["name"] for c in registry.failing_checks(t.gate))
                t.status_reason = f"failed the gate: {names}"
        policy_error: str | None = None
        if chosen is not None:
            t = trained[chosen.key]
            progress.stage("training policy", kind=t.kind)
            try:
                t.policy_artifact, t.policy_metrics = train_policy(t.model, frame, building, settings, progress=progress.epoch,
                                                                   init=champion_policy)
                _check_policy_artifact(t.policy_artifact)
            except LeaseLost:
                raise
            except Exception as exc:
                logger.exception("training run %s: control law training failed", run_id)
                policy_error = f"control law training failed: {type(exc).__name__}: {exc}"
                t.status_reason = f"passed the gate but was not promoted: {policy_error}"
        for i, t in enumerate(trained):
            if t.gate["passed"] and t.status_reason is None and (chosen is None or i != chosen.key):
                better = trained[chosen.key] if chosen is not None else None
                t.status_reason = (
                    f"passed the gate; the {better.kind} with the lower MAE was promoted" if better else "passed the gate"
                )

    progress.stage("promoting")
    progress.end_stage()
    return _record(
        sm,
        run_id=run_id,
        owner=owner,
        building_id=building.id,
        trained=trained,
        chosen=None if chosen is None or policy_error is not None else chosen.key,
        champion_version=champion_bytes[0] if champion_bytes is not None else None,
        data=(data_start, data_end, digest, len(rows)),
        policy_error=policy_error,
        seconds=time.monotonic() - started,
        keep_artifacts=settings.model_keep_artifacts,
        stage_seconds={**progress.stage_seconds, "startup_cpu": round(STARTUP_CPU_S, 2)}
        if STARTUP_CPU_S is not None else dict(progress.stage_seconds),
    )


def _record(sm: sessionmaker[Session], *, run_id: str, owner: str, building_id: str, trained: list[Trained],
            chosen: int | None, champion_version: int | None, data: tuple[datetime, datetime, str, int],
            policy_error: str | None, seconds: float, keep_artifacts: int,
            stage_seconds: dict[str, float] | None = None) -> str:
    """Store the run's versions, swap the champion, apply retention and finish the run, in one transaction."""
    data_start, data_end, digest, n_readings = data
    with sm() as session:
        registry.lock_building(session, building_id=building_id)
        run = session.scalars(
            select(TrainingRun).where(TrainingRun.id == run_id).with_for_update().execution_options(populate_existing=True)
        ).one()
        if run.status != "running" or run.lease_owner != owner:
            session.rollback()
            raise LeaseLost(f"training run {run_id} is {run.status}, held by {run.lease_owner}")
        current = registry.get_champion(session, building_id=building_id, with_artifacts=False)
        current_version = current.version if current is not None else None
        if chosen is not None and current_version != champion_version:
            # An admin changed the champion while we trained: our comparison is stale; let a human decide.
            trained[chosen].status_reason = (
                f"passed the gate against v{champion_version}, but the champion changed to v{current_version} "
                "during the run; not promoted automatically"
            )
            chosen = None
        version = registry.next_version(session, building_id=building_id)
        now = utcnow()
        rows: list[ModelVersion] = []
        for i, t in enumerate(trained):
            mv = ModelVersion(
                building_id=building_id,
                version=version + i,
                kind=t.kind,
                created_at=now,
                training_run_id=run_id,
                data_start=data_start,
                data_end=data_end,
                data_digest=digest,
                config=_jsonable(dataclasses.asdict(t.model.config)),
                metrics=_jsonable(t.model.metrics),
                history=_jsonable(t.model.history),
                gate=_jsonable(t.gate),
                status="candidate" if t.gate["passed"] else "rejected",
                status_reason=t.status_reason,
                artifact=t.artifact,
                policy_artifact=t.policy_artifact,
                policy_metrics=t.policy_metrics,
            )
            session.add(mv)
            rows.append(mv)
        session.flush()
        for mv in rows:
            if mv.status == "rejected":
                registry.audit(session, building_id=building_id, actor=training.SCHEDULER_ACTOR, action="reject",
                               from_version=current_version, to_version=mv.version, reason=mv.status_reason or "")
        promoted: int | None = None
        if chosen is not None:
            mv = rows[chosen]
            mae = trained[chosen].model.metrics.get("mae_c")
            registry.set_champion(
                session, new=mv, current=current, actor=training.SCHEDULER_ACTOR, action="auto_promote",
                reason=f"training run {run_id}: passed the gate (MAE {mae:.3f} degC) with a control law", now=now,
            )
            promoted = mv.version
        # Retention, in the same transaction (the building is locked): the champion just chosen keeps its artifacts.
        registry.prune_artifacts(session, building_id=building_id, keep=keep_artifacts,
                                 actor=training.SCHEDULER_ACTOR, now=now)
        if promoted is not None:
            summary = f"v{promoted} ({rows[chosen].kind}) promoted to champion"  # type: ignore[index]
        elif policy_error is not None:
            summary = f"no version promoted: {policy_error}"
        elif any(t.gate["passed"] for t in trained):
            summary = "no version promoted: " + "; ".join(
                t.status_reason or "" for t in trained if t.gate["passed"]
            )
        else:
            summary = "no version promoted: every version failed the gate"
        training.finish(session, run=run, now=now, result={
            "promoted_version": promoted,
            "champion_version": promoted if promoted is not None else current_version,
            "versions": [mv.version for mv in rows],
            "summary": summary,
            "data_start": data_start.isoformat(),
            "data_end": data_end.isoformat(),
            "n_readings": n_readings,
            "seconds": round(seconds, 1),
            # wall s per stage up to the promoting transaction, and "startup_cpu": the child's CPU s
            # before the run (the interpreter, torch and the service's imports)
            "stage_seconds": stage_seconds or {},
        })
        session.commit()
    logger.info("training run %s succeeded: %s", run_id, summary)
    return "succeeded"


def _jsonable(value: Any) -> Any:
    """Return ``value`` with numpy scalars as Python numbers and non-finite floats as None (strict JSON)."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


# --- entry point -------------------------------------------------------------------------------------------------


def _preload() -> None:
    """Import what a run imports lazily, for a spare child: the control law, the probes, the MPC, and
    torch._dynamo, which torch imports at a process's first optimiser (1.3-2.2 CPU s, once per child)."""
    import torch._dynamo  # noqa: F401

    from service.ml import mpc_planner, policy, probes  # noqa: F401


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m service.domain.training_worker", description=__doc__.splitlines()[0])
    parser.add_argument("run_id", nargs="?", help="the claimed run (omitted with --spare)")
    parser.add_argument("--owner", help="lease owner that claimed the run (omitted with --spare)")
    parser.add_argument("--parent-pid", type=int, default=None, help="abandon the run if this process goes away")
    parser.add_argument("--spare", action="store_true",
                        help="start up, then wait for the job on stdin: {run_id, owner, settings} (worker.Spare)")
    args = parser.parse_args(argv)
    if args.spare == (args.run_id is not None) or args.spare == (args.owner is not None):
        parser.error("give run_id and --owner, or --spare")
    global STARTUP_CPU_S
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if args.spare:
        _preload()
        text = sys.stdin.read()
        if not text.strip():
            return 0  # the worker stopped (or replaced) its spare before giving it a run
        STARTUP_CPU_S = 0.0  # started up before the run was given: none of the run's time
        job = json.loads(text)
        run_id, owner, settings_data = job["run_id"], job["owner"], job["settings"]
    else:
        STARTUP_CPU_S = time.process_time()
        run_id, owner, settings_data = args.run_id, args.owner, json.loads(sys.stdin.read())
    settings = Settings(_env_file=None, **settings_data)  # type: ignore[call-arg]
    engine = make_engine(settings.database_url)
    try:
        status = execute(make_sessionmaker(engine), run_id=run_id, owner=owner, settings=settings,
                         parent_pid=args.parent_pid)
    finally:
        engine.dispose()
    return 0 if status in ("succeeded", "failed") else 3


if __name__ == "__main__":
    code = main()
    # The outcome is committed and the engine disposed: skip the interpreter's teardown of torch and
    # its kin (a second or more a run, while the worker waits for the exit to claim the next run).
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
