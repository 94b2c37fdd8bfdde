"""The dashboard: server-rendered pages of lots, one lot's figures, and one panel; login and logout.

Pages need read access like the API; a browser without it is sent to ``/dashboard/login``,
which exchanges an API key for a session cookie (:mod:`defectfix.service.api.sessions`).
Everything a page shows is drawn here or served by this service (the CSP allows nothing else).
"""

import logging
from pathlib import Path as FilePath
from typing import Annotated

from fastapi import APIRouter, HTTPException, Path, Query, Request
from fastapi.responses import FileResponse, HTMLResponse, RedirectResponse
from fastapi.templating import Jinja2Templates
from markupsafe import Markup

from ... import crud, lotview
from ...bodies import read_small_form
from ...schemas import MAX_ID, MAX_PAGE, LotYieldPublic, Name, PanelPublic
from ..deps import PageAccess, SessionDep, StateDep, key_role
from ..sessions import COOKIE
__all__ = ["router", "auth_router"]

log = logging.getLogger(__name__)

TEMPLATES = FilePath(__file__).resolve().parents[2] / "templates"
router = APIRouter(prefix="/dashboard", tags=["dashboard"], dependencies=[PageAccess], include_in_schema=False,
                   default_response_class=HTMLResponse)
auth_router = APIRouter(prefix="/dashboard", tags=["dashboard"], include_in_schema=False,
                        default_response_class=HTMLResponse)
templates = Jinja2Templates(directory=TEMPLATES)
_LOGIN_BODY_BYTES = 4096
_HEATMAP_PX = 480
_LAYER_TITLES = {"hot": "type 1, hot pixels", "dead": "type 2, dead pixels", "stuck": "type 3, stuck sub-pixels"}


def _page(request: Request, name: str, context: dict, status_code: int = 200):
    signed_in = None
    if COOKIE in request.cookies and request.headers.get("X-API-Key") is None:
        signed_in = getattr(request.state, "role", None)
    response = templates.TemplateResponse(request, name, {**context, "signed_in": signed_in}, status_code=status_code)
    response.headers["Cache-Control"] = "no-store"  # pages may be private: no shared or back-button copy
    return response


@auth_router.get("/static/dashboard.css", response_class=FileResponse)
def stylesheet():
    return FileResponse(TEMPLATES / "dashboard.css", media_type="text/css")


@router.get("/")
def dashboard_slash():
    return RedirectResponse("/dashboard")


@router.get("")
def lots_page(request: Request, session: SessionDep, skip: Annotated[int, Query(ge=0, le=MAX_ID)] = 0):
    lots, count = crud.lot_yields(session, skip=skip, limit=MAX_PAGE)
    return _page(request, "lots.html", {
        "lots": [LotYieldPublic(**lot) for lot in lots], "count": count, "skip": skip, "page": MAX_PAGE})


@router.get("/lots/{lot}")
def lot_page(request: Request, lot: Name, session: SessionDep,
             skip: Annotated[int, Query(ge=0, le=MAX_ID)] = 0):
    lots, _ = crud.lot_yields(session, lot=lot)
    if not lots:
        return _page(request, "lot.html", {"lot": None, "name": lot}, status_code=404)
    panels, count = crud.list_panels(session, lot=lot, skip=skip, limit=MAX_PAGE)
    jobs = crud.latest_jobs(session, [p.id for p in panels])
    report = lotview.report_of_lot(session, lot)
    heatmaps = {}
    for name, counts in report.heatmap["counts"].items():
        uri, peak = lotview.heatmap_png(counts, report.heatmap["panels"], width_px=_HEATMAP_PX)
        width = counts.shape[1] * max(1, _HEATMAP_PX // counts.shape[1])  # the PNG's own width
        heatmaps[name] = {"uri": uri, "peak": peak, "total": int(counts.sum()), "title": _LAYER_TITLES[name],
                          "width": width}
    return _page(request, "lot.html", {
        "lot": LotYieldPublic(**lots[0]), "name": lot, "count": count, "skip": skip, "page": MAX_PAGE,
        "panels": [PanelPublic.of(p, jobs[p.id]) for p in panels], "report": report,
        "histogram": Markup(lotview.histogram_svg(report.psnr)), "heatmaps": heatmaps})


@router.get("/panels/{panel_id}")
def panel_page(request: Request, panel_id: Annotated[int, Path(ge=1, le=MAX_ID)], session: SessionDep):
    panel = crud.get_panel(session, panel_id)
    record = PanelPublic.of(panel, crud.latest_jobs(session, [panel_id])[panel_id])
    revisions, _ = crud.list_panels(session, serial=panel.serial, latest_only=False, limit=MAX_PAGE)
    return _page(request, "panel.html", {"panel": record, "revisions": revisions})


# --------------------------------------------------------------------------------------------
# Login and logout
# --------------------------------------------------------------------------------------------


def _local_next(value: str | None) -> str:
    """Where to go after logging in: a dashboard path of this server, never another site."""
    if value and value.startswith("/dashboard") and not value.startswith("//") and "\\" not in value:
        return value
    return "/dashboard"


def _same_origin(request: Request) -> None:
    """Refuse a form posted from another site (the browser names it in Origin)."""
    origin = request.headers.get("origin")
    if origin is not None and origin != f"{request.url.scheme}://{request.headers.get('host', '')}":
        raise HTTPException(403, f"the form was posted from another origin ({origin})")


@auth_router.get("/login")
def login_form(request: Request, state: StateDep, next: Annotated[str | None, Query(max_length=2048)] = None):
    return _page(request, "login.html", {"next": _local_next(next), "error": None,
                                         "hours": state.settings.session_max_age_s // 3600})


@auth_router.post("/login")
async def login(request: Request, state: StateDep):
    _same_origin(request)
    fields = await read_small_form(request, _LOGIN_BODY_BYTES)
    key = fields.get("api_key", "").strip()
    next_path = _local_next(fields.get("next"))
    role = key_role(state.settings, key)
    client = request.client.host if request.client else "?"
    if role not in ("read", "write"):
        log.warning("dashboard login refused from %s: not a configured key", client)
        context = {"next": next_path, "error": "That is not a configured API key.",
                   "hours": state.settings.session_max_age_s // 3600}
        return _page(request, "login.html", context, status_code=401)
    log.info("dashboard login from %s with a %s key", client, role)
    response = RedirectResponse(next_path, status_code=303)
    response.set_cookie(COOKIE, state.sessions.issue(key, role), max_age=state.settings.session_max_age_s,
                        path="/", httponly=True, samesite="strict", secure=request.url.scheme == "https")
    return response


@auth_router.post("/logout")
def logout(request: Request, state: StateDep):
    _same_origin(request)
    response = RedirectResponse("/dashboard/login" if not state.settings.public_read else "/dashboard",
                                status_code=303)
    response.delete_cookie(COOKIE, path="/", httponly=True, samesite="strict")
    return response


