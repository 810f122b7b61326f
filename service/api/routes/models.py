"""Model versions (the registry): list, detail, dashboard views, promote, rollback, audit log (admin)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, Query, Request

from service.api.deps import AdminDep, BuildingAccessDep, SessionDep
from service.api.schemas.errors import error_responses
from service.api.schemas.models import (
    AuditEntryPublic,
    AuditLogPublic,
    ConsistencyPublic,
    JacobianPublic,
    ModelVersionDetail,
    ModelVersionsPublic,
    ModelVersionSummary,
    PredictionsPublic,
    PromoteRequest,
    RollbackRequest,
)
from service.domain import model_views, registry

router = APIRouter(prefix="/v1/buildings/{building_id}", tags=["models"])

Version = Annotated[int, Path(ge=1, le=2**31 - 1, description="Model version number of the building")]
Window = Annotated[
    int | None, Query(ge=0, description="0-based index among the version's test windows (default: the last)")
]


def _cache(request: Request) -> model_views.ModelCache:
    return request.app.state.model_cache  # type: ignore[no-any-return]


@router.get("/models", response_model=ModelVersionsPublic, responses=error_responses(401, 403, 404, 503))
def list_models(building: BuildingAccessDep, _admin: AdminDep, session: SessionDep) -> ModelVersionsPublic:
    """Retrieve the building's model versions with metrics, gate verdicts and status, newest first."""
    found = registry.get_all(session, building_id=building.id)
    flags = registry.policy_flags(session, building_id=building.id)
    champion = next((mv.version for mv in found if mv.status == "champion"), None)
    return ModelVersionsPublic(
        champion_version=champion,
        models=[ModelVersionSummary.from_model(mv, has_policy=flags.get(mv.version, False)) for mv in found],
    )


@router.get(
    "/models/{version}", response_model=ModelVersionDetail, responses=error_responses(401, 403, 404, 503)
)
def get_model(building: BuildingAccessDep, _admin: AdminDep, version: Version, session: SessionDep) -> ModelVersionDetail:
    """Retrieve one version with its training curves, config, data window and control-law evaluation."""
    mv = registry.get(session, building_id=building.id, version=version)
    flags = registry.policy_flags(session, building_id=building.id)
    return ModelVersionDetail.from_detail(mv, has_policy=flags.get(version, False))


@router.get(
    "/models/{version}/jacobian", response_model=JacobianPublic, responses=error_responses(401, 403, 404, 409, 422, 503)
)
def get_jacobian(
    request: Request, building: BuildingAccessDep, _admin: AdminDep, version: Version, session: SessionDep,
    window: Window = None,
) -> JacobianPublic:
    """Retrieve the 96x96 Jacobian dT/du (degC per kW) of one test window."""
    item = model_views.load(session, _cache(request), building=building, version=version)
    return JacobianPublic(**model_views.jacobian(item, window=window))


@router.get(
    "/models/{version}/consistency",
    response_model=ConsistencyPublic,
    responses=error_responses(401, 403, 404, 409, 422, 503),
)
def get_consistency(
    request: Request, building: BuildingAccessDep, _admin: AdminDep, version: Version, session: SessionDep,
    window: Window = None,
) -> ConsistencyPublic:
    """Retrieve one window's trajectories with maximum / no cooling, and the MMD scatter of model vs data pairs."""
    item = model_views.load(session, _cache(request), building=building, version=version)
    return ConsistencyPublic(**model_views.consistency(item, window=window))


@router.get(
    "/models/{version}/predictions",
    response_model=PredictionsPublic,
    responses=error_responses(401, 403, 404, 409, 422, 503),
)
def get_predictions(
    request: Request, building: BuildingAccessDep, _admin: AdminDep, version: Version, session: SessionDep,
    window: Window = None,
    samples: Annotated[int, Query(ge=1, le=48, description="sample windows when no window is given")] = 4,
) -> PredictionsPublic:
    """Retrieve 96-step predictions vs measured for one test window, or for evenly spaced sample windows."""
    item = model_views.load(session, _cache(request), building=building, version=version)
    return PredictionsPublic(**model_views.predictions(item, window=window, samples=samples))


@router.post(
    "/models/{version}/promote",
    response_model=ModelVersionSummary,
    responses=error_responses(401, 403, 404, 409, 422, 503),
)
def promote_model(
    building: BuildingAccessDep, admin: AdminDep, version: Version, body: PromoteRequest, session: SessionDep
) -> ModelVersionSummary:
    """Make a version the champion; 409 if it failed the gate or has no control law, unless forced with a reason."""
    mv = registry.promote(
        session, building_id=building.id, version=version, actor=admin.actor, reason=body.reason, force=body.force
    )
    flags = registry.policy_flags(session, building_id=building.id)
    return ModelVersionSummary.from_model(mv, has_policy=flags.get(mv.version, False))


@router.post("/rollback", response_model=ModelVersionSummary, responses=error_responses(401, 403, 404, 409, 422, 503))
def rollback_model(
    building: BuildingAccessDep, admin: AdminDep, body: RollbackRequest, session: SessionDep
) -> ModelVersionSummary:
    """Make the previous champion (per the audit log) the champion again; 409 if there is none."""
    mv = registry.rollback(session, building_id=building.id, actor=admin.actor, reason=body.reason)
    flags = registry.policy_flags(session, building_id=building.id)
    return ModelVersionSummary.from_model(mv, has_policy=flags.get(mv.version, False))


@router.get("/audit", response_model=AuditLogPublic, responses=error_responses(401, 403, 404, 503))
def get_audit_log(building: BuildingAccessDep, _admin: AdminDep, session: SessionDep) -> AuditLogPublic:
    """Retrieve the building's model audit log, oldest first."""
    return AuditLogPublic(entries=[AuditEntryPublic.from_model(e) for e in registry.get_audit(session, building_id=building.id)])
