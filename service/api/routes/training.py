"""Training runs: queue one (admin), watch it (admin, or the building's gateway), list them (admin)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, Query, status

from service.api.deps import AdminDep, BuildingAccessDep, SessionDep, SettingsDep
from service.api.schemas.errors import error_responses
from service.api.schemas.training import TrainingRunCreate, TrainingRunPublic, TrainingRunsPublic
from service.domain import training

router = APIRouter(tags=["training"])

RunId = Annotated[str, Path(description="Training run id (uuid)")]


@router.post(
    "/v1/buildings/{building_id}/training-runs",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=TrainingRunPublic,
    responses=error_responses(401, 403, 404, 409, 422, 503),
)
def create_training_run(
    building: BuildingAccessDep,
    principal: AdminDep,
    session: SessionDep,
    settings: SettingsDep,
    body: TrainingRunCreate | None = None,
) -> TrainingRunPublic:
    """Queue a training run (admin); 409 naming the active run if the building has one queued or running."""
    body = body or TrainingRunCreate()
    run = training.create(
        session,
        building_id=building.id,
        trigger="manual",
        requested_by=principal.actor,
        kinds=body.kinds or settings.training_kinds,
        data_start=body.data_start,
        data_end=body.data_end,
    )
    return TrainingRunPublic.from_model(run, [])


@router.get(
    "/v1/buildings/{building_id}/training-runs",
    response_model=TrainingRunsPublic,
    responses=error_responses(401, 403, 404, 503),
)
def list_training_runs(
    building: BuildingAccessDep,
    _admin: AdminDep,
    session: SessionDep,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Annotated[int, Query(ge=0, le=2**31 - 1)] = 0,
) -> TrainingRunsPublic:
    """Retrieve the building's training runs, newest first (admin)."""
    runs = training.get_all(session, building_id=building.id, limit=limit, offset=offset)
    produced = training.versions_of(session, run_ids=[r.id for r in runs])
    return TrainingRunsPublic(training_runs=[TrainingRunPublic.from_model(r, produced[r.id]) for r in runs])


@router.get(
    "/v1/buildings/{building_id}/training-runs/{run_id}",
    response_model=TrainingRunPublic,
    responses=error_responses(401, 403, 404, 503),
)
def get_building_training_run(building: BuildingAccessDep, run_id: RunId, session: SessionDep) -> TrainingRunPublic:
    """Retrieve one run of the building (admin, or the building's gateway waiting for training)."""
    run = training.get(session, run_id=run_id, building_id=building.id)
    return TrainingRunPublic.from_model(run, training.versions_of(session, run_ids=[run.id])[run.id])


@router.get(
    "/v1/training-runs/{run_id}",
    response_model=TrainingRunPublic,
    responses=error_responses(401, 403, 404, 503),
)
def get_training_run(run_id: RunId, _admin: AdminDep, session: SessionDep) -> TrainingRunPublic:
    """Retrieve a training run by id (admin)."""
    run = training.get(session, run_id=run_id)
    return TrainingRunPublic.from_model(run, training.versions_of(session, run_ids=[run.id])[run.id])
