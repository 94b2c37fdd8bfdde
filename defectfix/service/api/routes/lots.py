"""Lots: yield by ISO class alone and after correction; a lot's report and CSV export."""

from typing import Annotated

from fastapi import APIRouter, Query
from fastapi.responses import Response

from ... import crud, lotview
from ...errors import NotFoundError
from ...schemas import MAX_ID, MAX_PAGE, LotReportPublic, LotsPublic, LotYieldPublic, Name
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


@router.get("/{lot}/report", response_model=LotReportPublic, responses=errors(404),
            summary="A lot's PSNR histogram before/after, yield by ISO class and defect heat maps")
def read_lot_report(
    lot: Name,
    session: SessionDep,
    bins_x: Annotated[int | None, Query(ge=1, le=512, description="Heat map columns (default <= 80).")] = None,
    bins_y: Annotated[int | None, Query(ge=1, le=512, description="Heat map rows (default: the aspect).")] = None,
):
    return lotview.report_of_lot(session, lot, bins_x=bins_x, bins_y=bins_y).to_dict()


@router.get("/{lot}/panels.csv", response_class=Response, summary="A lot's panels as CSV (one row per serial)",
            responses={**errors(404), 200: {"content": {"text/csv": {"schema": {"type": "string"}}},
                                            "description": "One row per panel, newest first."}})
def export_lot(lot: Name, session: SessionDep):
    text = lotview.csv_export(lotview.report_of_lot(session, lot, bins_x=1, bins_y=1))
    return Response(text, media_type="text/csv; charset=utf-8",
                    headers={"Content-Disposition": f'attachment; filename="lot-{lot}.csv"'})
