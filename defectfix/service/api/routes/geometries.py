"""Geometries a panel can be registered with."""

from fastapi import APIRouter

from ...schemas import GeometriesPublic, GeometryPublic
from ..deps import ReadAccess, StateDep
from ..responses import READ_ERRORS

router = APIRouter(prefix="/v1/geometries", tags=["geometries"], dependencies=[ReadAccess],
                   responses=READ_ERRORS)


@router.get("", response_model=GeometriesPublic, summary="Known geometry names and their panel sizes")
def list_geometries(state: StateDep):
    data = [GeometryPublic.of(name, g) for name, g in state.geometries.items()]
    return GeometriesPublic(data=data, count=len(data))
