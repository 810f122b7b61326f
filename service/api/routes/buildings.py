"""Buildings."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, status

from service.api.deps import AdminDep, BuildingAccessDep, PrincipalDep, SessionDep
from service.api.schemas.buildings import (
    BuildingCreate,
    BuildingCreated,
    BuildingPublic,
    BuildingsPublic,
    ControlSettingsPublic,
    ControlUpdate,
    GatewayTokenRotated,
)
from service.api.schemas.errors import error_responses
from service.domain import buildings

router = APIRouter(prefix="/v1/buildings", tags=["buildings"])


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=BuildingCreated,
    responses=error_responses(401, 403, 422, 503),
)
def create_building(body: BuildingCreate, _admin: AdminDep, session: SessionDep) -> BuildingCreated:
    """Create a building (admin). The response carries its gateway token, shown this once."""
    building, token = buildings.create(
        session,
        name=body.name,
        timezone=body.timezone,
        comfort=body.comfort_band(),
        hvac=body.hvac_limits(),
        peak=body.peak_window(),
        control=body.control_settings(),
    )
    return BuildingCreated.from_model_and_token(building, token)


@router.get("", response_model=BuildingsPublic, responses=error_responses(401, 403, 503))
def list_buildings(
    principal: PrincipalDep,
    session: SessionDep,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Annotated[int, Query(ge=0, le=2**31 - 1)] = 0,
) -> BuildingsPublic:
    """Retrieve buildings: all for the admin, its own for a gateway."""
    if principal.is_admin:
        found = buildings.get_all(session, limit=limit, offset=offset)
    else:
        assert principal.building_id is not None
        found = [buildings.get(session, building_id=principal.building_id)] if offset == 0 else []
    return BuildingsPublic(buildings=[BuildingPublic.from_model(b) for b in found])


@router.get("/{building_id}", response_model=BuildingPublic, responses=error_responses(401, 403, 404, 503))
def get_building(building: BuildingAccessDep) -> BuildingPublic:
    """Retrieve a building."""
    return BuildingPublic.from_model(building)


@router.post(
    "/{building_id}/gateway-token",
    response_model=GatewayTokenRotated,
    responses=error_responses(401, 403, 404, 503),
)
def rotate_gateway_token(building_id: str, _admin: AdminDep, session: SessionDep) -> GatewayTokenRotated:
    """Issue a new gateway token for the building (admin). The old one is refused from the next request
    on; the new one is in this response only."""
    token = buildings.rotate_gateway_token(session, building_id=building_id)
    return GatewayTokenRotated(building_id=building_id, gateway_token=token)


@router.get(
    "/{building_id}/control", response_model=ControlSettingsPublic, responses=error_responses(401, 403, 404, 503)
)
def get_control(building: BuildingAccessDep, _admin: AdminDep) -> ControlSettingsPublic:
    """Retrieve the building's control settings (admin)."""
    return ControlSettingsPublic.from_domain(buildings.control_of(building))


@router.put(
    "/{building_id}/control",
    response_model=ControlSettingsPublic,
    responses=error_responses(401, 403, 404, 422, 503),
)
def update_control(
    building: BuildingAccessDep, admin: AdminDep, body: ControlUpdate, session: SessionDep
) -> ControlSettingsPublic:
    """Change some of the building's control settings (admin), audited with the reason; the fields left
    out keep their value. A bad value answers 422 naming the field, and nothing is changed."""
    control = buildings.update_control(
        session, building_id=building.id, changes=body.changes(), actor=admin.actor, reason=body.reason
    )
    return ControlSettingsPublic.from_domain(control)
