"""Panels: register a defect map (JSON body or file upload), read, list, request a correction."""

from typing import Annotated, Literal

from fastapi import APIRouter, File, Form, Path, Query, Response, UploadFile, status

from ... import crud, intake
from ...schemas import MAX_ID, MAX_PAGE, JobPublic, Name, PanelCreate, PanelPublic, PanelsPublic
from ...worker import queue_correction
from ..deps import ReadAccess, SessionDep, StateDep, WriteAccess
from ..responses import READ_ERRORS, WRITE_ERRORS, errors

router = APIRouter(prefix="/v1/panels", tags=["panels"], dependencies=[ReadAccess], responses=READ_ERRORS)

PanelId = Annotated[int, Path(ge=1, le=MAX_ID)]
_REGISTER_ERRORS = {**WRITE_ERRORS, **errors(409)}
_REPEAT = {200: {"model": PanelPublic, "description": "The same serial and map were registered before: "
                                                      "the stored record."}}
_MAP_MEDIA = {"json": "application/json", "csv": "text/csv", "png": "image/png"}


def _panel_answer(state, response: Response, panel, created: bool) -> PanelPublic:
    response.status_code = status.HTTP_201_CREATED if created else status.HTTP_200_OK
    if created:
        return PanelPublic.of(panel, {})
    with state.db.read() as session:
        return PanelPublic.of(panel, crud.latest_jobs(session, [panel.id])[panel.id])


@router.post("", response_model=PanelPublic, status_code=status.HTTP_201_CREATED, dependencies=[WriteAccess],
             summary="Register a panel's defect map (JSON)", responses={**_REPEAT, **_REGISTER_ERRORS})
def register_panel(body: PanelCreate, state: StateDep, response: Response):
    panel, created = intake.submit_panel(state, serial=body.serial, lot=body.lot, geometry=body.geometry,
                                         data=body.defect_map.model_dump(exclude_none=True), fmt="json")
    return _panel_answer(state, response, panel, created)


@router.post("/upload", response_model=PanelPublic, status_code=status.HTTP_201_CREATED,
             dependencies=[WriteAccess], summary="Register a panel's defect map (file: JSON, CSV or PNG mask)",
             responses={**_REPEAT, **_REGISTER_ERRORS})
def upload_panel(
    state: StateDep,
    response: Response,
    serial: Annotated[Name, Form()],
    lot: Annotated[Name, Form()],
    defect_map: Annotated[UploadFile, File(description="A .json, .csv or .png defect map file.")],
    geometry: Annotated[Name, Form()] = "prototype",
    format: Annotated[Literal["json", "csv", "png"] | None, Form(
        description="The file's format; default from its name, media type or content.")] = None,
):
    data = defect_map.file.read()
    fmt = intake.detect_format(data, declared=format, filename=defect_map.filename,
                               content_type=defect_map.content_type)
    panel, created = intake.submit_panel(state, serial=serial, lot=lot, geometry=geometry, data=data, fmt=fmt)
    return _panel_answer(state, response, panel, created)


@router.get("", response_model=PanelsPublic, summary="List panels (newest first), filtered and paginated")
def list_panels(
    session: SessionDep,
    lot: Name | None = None,
    serial: Name | None = None,
    iso_class: Literal["I", "II", "III", "IV", "worse than IV"] | None = None,
    iso_pass: bool | None = None,
    latest_only: Annotated[bool, Query(description="Only each serial's newest revision.")] = True,
    skip: Annotated[int, Query(ge=0, le=MAX_ID)] = 0,
    limit: Annotated[int, Query(ge=1, le=MAX_PAGE)] = 100,
):
    panels, count = crud.list_panels(session, lot=lot, serial=serial, iso_class=iso_class, iso_pass=iso_pass,
                                     latest_only=latest_only, skip=skip, limit=limit)
    jobs = crud.latest_jobs(session, [p.id for p in panels])
    return PanelsPublic(data=[PanelPublic.of(p, jobs[p.id]) for p in panels], count=count)


@router.get("/{panel_id:int}", response_model=PanelPublic, summary="A panel's record: class, correction, decision",
            responses=errors(404))
def read_panel(panel_id: PanelId, session: SessionDep):
    panel = crud.get_panel(session, panel_id)
    return PanelPublic.of(panel, crud.latest_jobs(session, [panel_id])[panel_id])


@router.get("/{panel_id:int}/defect-map", summary="The panel's defect map as stored (JSON, CSV or PNG mask)",
            response_class=Response, responses={**errors(404), 200: {"content": {
                "application/json": {}, "text/csv": {}, "image/png": {}}}})
def read_defect_map(panel_id: PanelId, session: SessionDep, format: Literal["json", "csv", "png"] = "json"):
    data = crud.defect_map_of(crud.get_panel(session, panel_id)).to_bytes(format)
    return Response(content=data, media_type=_MAP_MEDIA[format])


@router.post("/{panel_id:int}/corrections", response_model=JobPublic, status_code=status.HTTP_202_ACCEPTED,
             dependencies=[WriteAccess], summary="Request a correction: a job id to follow",
             responses={200: {"model": JobPublic, "description": "A correction of this panel is already "
                                                                 "queued or running: that job."},
                        **WRITE_ERRORS, **errors(404)})
def request_correction(panel_id: PanelId, state: StateDep, response: Response):
    job, created = queue_correction(state, panel_id)
    response.status_code = status.HTTP_202_ACCEPTED if created else status.HTTP_200_OK
    return JobPublic.of(job)
