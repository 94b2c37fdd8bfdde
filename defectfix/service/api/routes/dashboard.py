"""The dashboard: server-rendered pages (Jinja2, no build step) over the same storage functions."""

from pathlib import Path as FilePath
from typing import Annotated

from fastapi import APIRouter, Path, Query, Request
from fastapi.responses import HTMLResponse, RedirectResponse
from fastapi.templating import Jinja2Templates

from ... import crud
from ...schemas import MAX_ID, MAX_PAGE, LotYieldPublic, Name, PanelPublic
from ..deps import ReadAccess, SessionDep

router = APIRouter(prefix="/dashboard", tags=["dashboard"], dependencies=[ReadAccess], include_in_schema=False,
                   default_response_class=HTMLResponse)
templates = Jinja2Templates(directory=FilePath(__file__).resolve().parents[2] / "templates")


@router.get("/", include_in_schema=False)
def dashboard_slash():
    return RedirectResponse("/dashboard")


@router.get("")
def lots_page(request: Request, session: SessionDep, skip: Annotated[int, Query(ge=0, le=MAX_ID)] = 0):
    lots, count = crud.lot_yields(session, skip=skip, limit=MAX_PAGE)
    return templates.TemplateResponse(request, "lots.html", {
        "lots": [LotYieldPublic(**lot) for lot in lots], "count": count, "skip": skip, "page": MAX_PAGE})


@router.get("/lots/{lot}")
def lot_page(request: Request, lot: Name, session: SessionDep,
             skip: Annotated[int, Query(ge=0, le=MAX_ID)] = 0):
    lots, _ = crud.lot_yields(session, lot=lot)
    panels, count = crud.list_panels(session, lot=lot, skip=skip, limit=MAX_PAGE)
    jobs = crud.latest_jobs(session, [p.id for p in panels])
    return templates.TemplateResponse(request, "lot.html", {
        "lot": LotYieldPublic(**lots[0]) if lots else None, "name": lot, "count": count, "skip": skip,
        "page": MAX_PAGE, "panels": [PanelPublic.of(p, jobs[p.id]) for p in panels]},
        status_code=200 if lots else 404)


@router.get("/panels/{panel_id}")
def panel_page(request: Request, panel_id: Annotated[int, Path(ge=1, le=MAX_ID)], session: SessionDep):
    panel = crud.get_panel(session, panel_id)
    record = PanelPublic.of(panel, crud.latest_jobs(session, [panel_id])[panel_id])
    revisions, _ = crud.list_panels(session, serial=panel.serial, latest_only=False, limit=MAX_PAGE)
    return templates.TemplateResponse(request, "panel.html", {"panel": record, "revisions": revisions})
