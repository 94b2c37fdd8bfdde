"""Lots: yield by ISO class alone and after correction."""

from typing import Annotated

from fastapi import APIRouter, Query

from ... import crud
from ...errors import NotFoundError
from ...schemas import MAX_ID, MAX_PAGE, LotsPublic, LotYieldPublic, Name
from ..deps import ReadAccess, SessionDep
from ..responses import READ_ERRORS, errors

router = APIRouter(prefix="/v1/lots", tags=["lots"], dependencies=[ReadAccess],
                   responses=READ_ERRORS)


@router.get("", response_model=LotsPublic, summary="Yield of every lot (by name)")
def list_lots(
    session: SessionDep,
    skip: Annotated[int, Query(ge=0, le=MAX_ID)] = 0,
    limit: Annotated[int, Query(ge=1, le=MAX_PAGE)] = 100,
):
    lots, count = crud.lot_yields(session, skip=skip, limit=limit)
    return LotsPublic(data=lots, count=count)


@router.get("/{lot}", response_model=LotYieldPublic, summary="Yield of one lot",
            responses=errors(404))
def read_lot(lot: Name, session: SessionDep):
    lots, _ = crud.lot_yields(session, lot=lot)
    if not lots:
        raise NotFoundError(f"no panel is registered in lot {lot!r}")
    return lots[0]
