"""The model registry: model versions per building, the champion, promotion, rollback, the audit log.

Invariants (DESIGN.md "Registry and gates"; MLflow aliases, TFX blessing, SageMaker approval):

- Exactly one champion per building, held by the database too: a partial unique index on
  ``model_versions(building_id) WHERE status = 'champion'``. A change of champion retires the
  old one and crowns the new one in ONE transaction, in that order (the index is checked per
  statement), with the building row locked (``SELECT ... FOR UPDATE`` on Postgres,
  ``BEGIN IMMEDIATE`` on SQLite) so two concurrent promotions queue instead of racing.
- Every change of champion, and every version the gate rejects, appends one row to the audit
  log (who, when, action, from, to, why). Rollback goes back along that log.
- A version that failed its gate, or has no control law (``policy_artifact``), is only
  promoted with ``force=True`` and a reason. The first version gets no free pass: the gate's
  absolute checks apply to it like to any other.
- Retention (:func:`prune_artifacts`, after every training run): the artifacts of a version that is
  not the champion, not among the ``keep`` newest and not among the ``keep`` previous champions the
  rollback stack holds are emptied, and audited (``prune``); its row stays. A pruned version cannot
  be promoted (not even forced), rolled back to or inspected: a 409 says why.

The functions that choose (:func:`choose_promotion`, :func:`rollback_target`,
:func:`retained_versions`) are pure and tested on their own; the rest take an explicit session
and commit their unit of work.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from datetime import datetime
from typing import Any, Protocol

from sqlalchemy import bindparam, func, select, update
from sqlalchemy.orm import Session, undefer

from service.domain.errors import ConflictError, ErrorDetail, InvalidInputError, NotFoundError
from service.storage.base import utcnow
from service.storage.db import begin_write
from service.storage.models import Building, ModelAuditEntry, ModelVersion

logger = logging.getLogger(__name__)

# Audit actions that change the champion (``reject`` does not).
PROMOTING_ACTIONS = ("promote", "force_promote", "auto_promote")
CHAMPION_CHANGES = (*PROMOTING_ACTIONS, "rollback")


# --- pure decisions ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Candidate:
    """A freshly trained version as the promotion choice sees it."""

    key: int  # caller's handle (index in the run, or version number)
    kind: str  # "modnn" | "lstm"
    gate_passed: bool
    mae_c: float | None  # test MAE, degC


def choose_promotion(candidates: Sequence[Candidate]) -> Candidate | None:
    """Return the candidate to promote: the lowest MAE among those that passed the gate, or None.

    A tie goes to ModNN (physically consistent by construction), then to the earlier candidate.
    """
    passed = [c for c in candidates if c.gate_passed and c.mae_c is not None]
    if not passed:
        return None
    order = {c.key: i for i, c in enumerate(candidates)}
    return min(passed, key=lambda c: (c.mae_c, c.kind != "modnn", order[c.key]))


class AuditLike(Protocol):
    """What :func:`rollback_target` reads of an audit entry."""

    action: str
    from_version: int | None
    to_version: int | None


def rollback_stack(entries: Iterable[AuditLike]) -> list[int]:
    """Return the versions successive rollbacks go back to, the next one last (replaying the log in order).

    The log is read as a stack: each promotion pushes the champion it replaced, each rollback
    pops one. So after v1 -> v2 -> v3, rollbacks go to v2, then v1, then nowhere (not back to v3).
    """
    stack: list[int] = []
    for entry in entries:
        if entry.action in PROMOTING_ACTIONS:
            if entry.from_version is not None:
                stack.append(entry.from_version)
        elif entry.action == "rollback" and stack:
            stack.pop()
    return stack


def rollback_target(entries: Iterable[AuditLike]) -> int | None:
    """Return the version a rollback goes back to (the top of :func:`rollback_stack`), or None."""
    stack = rollback_stack(entries)
    return stack[-1] if stack else None


def retained_versions(versions: Iterable[int], *, champion: int | None, rollback: Sequence[int], keep: int) -> set[int]:
    """Return the versions whose artifacts retention keeps: all of them if ``keep`` is 0, else the
    champion, the ``keep`` newest versions and the first ``keep`` distinct versions the rollback stack
    (``rollback``, the next rollback's target last) goes back to, so ``keep`` successive rollbacks
    find their models."""
    versions = set(versions)
    if keep <= 0:
        return versions
    kept = set(sorted(versions, reverse=True)[:keep])
    if champion is not None:
        kept.add(champion)
    previous: list[int] = []
    for v in reversed(rollback):
        if len(previous) == keep:
            break
        if v not in previous:
            previous.append(v)
    return kept | (set(previous) & versions)


def failing_checks(gate: dict[str, Any] | None) -> list[dict[str, Any]]:
    """Return the gate report's failed checks (all of them if the report is missing or malformed)."""
    checks = (gate or {}).get("checks")
    if not isinstance(checks, list):
        return [{"name": "gate", "reason": "no gate report"}]
    return [c for c in checks if isinstance(c, dict) and not c.get("passed")]


# --- queries ---------------------------------------------------------------------------------------


def get_all(session: Session, *, building_id: str) -> Sequence[ModelVersion]:
    """Return the building's versions, newest first (artifacts not loaded)."""
    stmt = (
        select(ModelVersion).where(ModelVersion.building_id == building_id).order_by(ModelVersion.version.desc())
    )
    return session.scalars(stmt).all()


def policy_flags(session: Session, *, building_id: str) -> dict[int, bool]:
    """Return, per version, whether it carries a control law (without loading any artifact)."""
    stmt = select(ModelVersion.version, ModelVersion.policy_artifact.is_not(None)).where(
        ModelVersion.building_id == building_id
    )
    return {int(v): bool(flag) for v, flag in session.execute(stmt)}


def get(session: Session, *, building_id: str, version: int, with_artifacts: bool = False) -> ModelVersion:
    """Return version ``version`` of the building, or raise NotFoundError."""
    stmt = select(ModelVersion).where(ModelVersion.building_id == building_id, ModelVersion.version == version)
    if with_artifacts:
        stmt = stmt.options(undefer(ModelVersion.artifact), undefer(ModelVersion.policy_artifact))
    found = session.scalars(stmt).first()
    if found is None:
        raise NotFoundError(f"model version {version} of building {building_id!r} not found")
    return found


def get_champion(session: Session, *, building_id: str, with_artifacts: bool = True) -> ModelVersion | None:
    """Return the building's champion (with ``artifact`` and ``policy_artifact`` loaded), or None."""
    stmt = select(ModelVersion).where(ModelVersion.building_id == building_id, ModelVersion.status == "champion")
    if with_artifacts:
        stmt = stmt.options(undefer(ModelVersion.artifact), undefer(ModelVersion.policy_artifact))
    return session.scalars(stmt).first()


def champion_ref(session: Session, building_id: str) -> tuple[int, int] | None:
    """Return (model_version id, version number) of the building's champion, or None: one row of the
    partial unique index, no artifacts (the decisions' ChampionCache lookup)."""
    row = session.execute(_CHAMPION_REF, {"building_id": building_id}).first()
    return None if row is None else (int(row[0]), int(row[1]))


def champion_refs(session: Session, building_ids: Sequence[str]) -> dict[str, tuple[int, int]]:
    """:func:`champion_ref` of many buildings in one query (those without a champion left out)."""
    rows = session.execute(
        select(ModelVersion.building_id, ModelVersion.id, ModelVersion.version).where(
            ModelVersion.building_id.in_(list(building_ids)), ModelVersion.status == "champion"
        )
    ).all()
    return {str(b): (int(i), int(v)) for b, i, v in rows}


_CHAMPION_REF = select(ModelVersion.id, ModelVersion.version).where(
    ModelVersion.building_id == bindparam("building_id"), ModelVersion.status == "champion"
)


def get_champion_version(session: Session, *, building_id: str) -> int | None:
    """Return the champion's version number, or None (:func:`champion_ref`)."""
    ref = champion_ref(session, building_id)
    return None if ref is None else ref[1]


def get_audit(session: Session, *, building_id: str, limit: int = 1000) -> Sequence[ModelAuditEntry]:
    """Return the building's audit log in the order it was written."""
    stmt = (
        select(ModelAuditEntry)
        .where(ModelAuditEntry.building_id == building_id)
        .order_by(ModelAuditEntry.id)
        .limit(limit)
    )
    return session.scalars(stmt).all()


def prune_artifacts(
    session: Session, *, building_id: str, keep: int, actor: str, now: datetime | None = None
) -> list[int]:
    """Empty the artifacts of the versions :func:`retained_versions` does not keep; return them.

    One ``prune`` audit entry names them. The caller holds :func:`lock_building` (so no promotion
    of a version being pruned interleaves) and commits. ``keep`` 0 prunes nothing.
    """
    if keep <= 0:
        return []
    rows = session.execute(
        select(ModelVersion.version, ModelVersion.status, ModelVersion.artifacts_pruned_at).where(
            ModelVersion.building_id == building_id
        )
    ).all()
    champion = next((int(v) for v, status, _ in rows if status == "champion"), None)
    stack = rollback_stack(get_audit(session, building_id=building_id, limit=1_000_000))
    kept = retained_versions((int(v) for v, _, _ in rows), champion=champion, rollback=stack, keep=keep)
    pruned = sorted(int(v) for v, _, at in rows if at is None and int(v) not in kept)
    if not pruned:
        return []
    now = now or utcnow()
    mine = (ModelVersion.building_id == building_id, ModelVersion.version.in_(pruned))
    session.execute(update(ModelVersion).where(*mine).values(artifact=b"", artifacts_pruned_at=now))
    session.execute(
        update(ModelVersion).where(*mine, ModelVersion.policy_artifact.is_not(None)).values(policy_artifact=b"")
    )
    names = ", ".join(f"v{v}" for v in pruned)
    audit(
        session,
        building_id=building_id,
        actor=actor,
        action="prune",
        from_version=None,
        to_version=None,
        reason=(
            f"artifacts of {names} emptied by retention (MODNN_MODEL_KEEP_ARTIFACTS={keep}: the champion, "
            f"the {keep} newest versions and the {keep} previous champions keep theirs)"
        ),
        at=now,
    )
    logger.info("building %s: artifacts of %s pruned (keep %d)", building_id, names, keep)
    return pruned


def pruned_conflict(mv: ModelVersion, what: str) -> ConflictError:
    """The 409 for a version whose artifacts retention emptied: ``what`` it cannot be."""
    at = mv.artifacts_pruned_at.isoformat() if mv.artifacts_pruned_at is not None else "?"
    return ConflictError(
        f"v{mv.version}'s artifacts were emptied by retention at {at} (MODNN_MODEL_KEEP_ARTIFACTS): "
        f"it cannot be {what}; its metrics, gate report and history remain",
        [ErrorDetail(field="artifact", reason="emptied by retention")],
    )


def next_version(session: Session, *, building_id: str) -> int:
    """Return the next version number of the building (call inside the write transaction)."""
    current = session.scalar(select(func.max(ModelVersion.version)).where(ModelVersion.building_id == building_id))
    return int(current or 0) + 1


# --- changes ------------------------------------------------------------------------------------------


def lock_building(session: Session, *, building_id: str) -> Building:
    """Start a write transaction that serialises registry changes of this building; return it.

    SQLite: ``BEGIN IMMEDIATE`` (one writer at a time). Postgres: the building row
    ``FOR UPDATE``, so concurrent promotions, rollbacks and run outcomes of one building queue.
    """
    begin_write(session)
    # populate_existing: the row as locked, not the copy an earlier read of the request (the
    # authorisation) left in the session, so a caller that reads the building's settings sees the last ones.
    building = session.scalars(
        select(Building).where(Building.id == building_id).with_for_update().execution_options(populate_existing=True)
    ).first()
    if building is None:
        raise NotFoundError(f"building {building_id!r} not found")
    return building


def audit(
    session: Session,
    *,
    building_id: str,
    actor: str,
    action: str,
    from_version: int | None,
    to_version: int | None,
    reason: str,
    at: datetime | None = None,
    details: dict[str, Any] | None = None,
) -> ModelAuditEntry:
    """Append one entry to the audit log (flushed, not committed); ``details``: what changed, as JSON."""
    entry = ModelAuditEntry(
        building_id=building_id,
        at=at or utcnow(),
        actor=actor,
        action=action,
        from_version=from_version,
        to_version=to_version,
        reason=reason,
        details=details,
    )
    session.add(entry)
    session.flush()
    return entry


def set_champion(
    session: Session,
    *,
    new: ModelVersion,
    current: ModelVersion | None,
    actor: str,
    action: str,
    reason: str,
    now: datetime | None = None,
) -> None:
    """Retire ``current`` and crown ``new`` (flushed in that order), and audit it; no commit.

    The caller holds :func:`lock_building` and commits: the swap and its audit row are one
    transaction, so no reader ever sees two champions or none in between.
    """
    now = now or utcnow()
    if current is not None and current.id != new.id:
        current.status = "retired"
        current.status_reason = f"replaced by v{new.version} ({action} by {actor})"
        session.flush()  # the old champion leaves the partial unique index first
    new.status = "champion"
    new.status_reason = reason
    new.promoted_at = now
    session.flush()
    audit(
        session,
        building_id=new.building_id,
        actor=actor,
        action=action,
        from_version=current.version if current is not None else None,
        to_version=new.version,
        reason=reason,
        at=now,
    )
    logger.info(
        "building %s: champion v%s -> v%s (%s by %s)",
        new.building_id,
        current.version if current is not None else None,
        new.version,
        action,
        actor,
    )


def promote(
    session: Session, *, building_id: str, version: int, actor: str, reason: str = "", force: bool = False
) -> ModelVersion:
    """Make ``version`` the champion (admin action); refuse a failed gate or a missing control law unless forced."""
    reason = reason.strip()
    if force and not reason:
        raise InvalidInputError(
            "a forced promotion needs a reason", [ErrorDetail(field="reason", reason="must not be empty when force=true")]
        )
    lock_building(session, building_id=building_id)
    target = get(session, building_id=building_id, version=version)
    current = get_champion(session, building_id=building_id, with_artifacts=False)
    if current is not None and current.id == target.id:
        raise ConflictError(f"v{version} is already the champion of building {building_id!r}")
    if target.artifacts_pruned_at is not None:
        session.rollback()
        raise pruned_conflict(target, "promoted, not even forced")
    refusals = [
        ErrorDetail(field=c.get("name"), reason=str(c.get("reason", "failed")))
        for c in failing_checks(target.gate)
    ]
    if target.policy_artifact is None:
        refusals.append(ErrorDetail(field="policy_artifact", reason="no control law was trained on this model"))
    if refusals and not force:
        session.rollback()
        what = "failed the gate" if failing_checks(target.gate) else "has no control law"
        raise ConflictError(
            f"v{version} {what}; promote it with force=true and a reason to override", refusals
        )
    action = "force_promote" if refusals else "promote"
    set_champion(
        session,
        new=target,
        current=current,
        actor=actor,
        action=action,
        reason=reason or "promoted by an admin",
    )
    session.commit()
    return target


def rollback(session: Session, *, building_id: str, actor: str, reason: str = "") -> ModelVersion:
    """Make the previous champion (per the audit log) the champion again; return it."""
    lock_building(session, building_id=building_id)
    current = get_champion(session, building_id=building_id, with_artifacts=False)
    if current is None:
        session.rollback()
        raise ConflictError(f"building {building_id!r} has no champion to roll back from")
    target_version = rollback_target(get_audit(session, building_id=building_id, limit=1_000_000))
    if target_version is None:
        session.rollback()
        raise ConflictError(f"building {building_id!r} has no previous champion to roll back to")
    if target_version == current.version:
        session.rollback()
        raise ConflictError(f"the previous champion v{target_version} is the current champion")
    try:
        target = get(session, building_id=building_id, version=target_version)
    except NotFoundError:
        session.rollback()
        raise ConflictError(f"the previous champion v{target_version} no longer exists") from None
    if target.artifacts_pruned_at is not None:
        session.rollback()
        raise pruned_conflict(target, "rolled back to (promote a version that kept its artifacts)")
    set_champion(
        session,
        new=target,
        current=current,
        actor=actor,
        action="rollback",
        reason=reason.strip() or f"rolled back from v{current.version}",
    )
    session.commit()
    return target
