"""Panels: register a defect map (JSON body or file upload), read, list, request a correction.

The two registering routes declare no body parameter: FastAPI would read and parse a declared
body before the access check runs. They check the key first (a dependency), then stream the
body in through a :class:`~defectfix.service.bodies.StreamGuard` and parse it off the event
loop. Their request bodies are described in the OpenAPI document by ``openapi_extra``.
"""

from typing import Annotated, Literal

from fastapi import APIRouter, Path, Query, Request, Response, status
from fastapi.concurrency import run_in_threadpool

from ... import crud, intake
from ...bodies import read_panel_json, read_panel_upload
from ...schemas import MAX_ID, MAX_PAGE, JobPublic, Name, PanelPublic, PanelsPublic
from ...worker import queue_correction
from ..deps import ReadAccess, SessionDep, StateDep, WriteAccess
from ..responses import READ_ERRORS, WRITE_ERRORS, errors

router = APIRouter(prefix="/v1/panels", tags=["panels"], dependencies=[ReadAccess], responses=READ_ERRORS)

PanelId = Annotated[int, Path(ge=1, le=MAX_ID)]
_REGISTER_ERRORS = {**WRITE_ERRORS, **errors(400, 409, 415)}
_REPEAT = {200: {"model": PanelPublic, "description": "The same serial and map were registered before: "
                                                      "the stored record."}}
_MAP_MEDIA = {"json": "application/json", "csv": "text/csv", "png": "image/png"}

JSON_BODY = {"requestBody": {"required": True, "content": {"application/json": {
    "schema": {"$ref": "#/components/schemas/PanelCreate"}}}}}
UPLOAD_BODY = {"requestBody": {"required": True, "content": {"multipart/form-data": {
    "schema": {"$ref": "#/components/schemas/PanelUpload"},
    "encoding": {"defect_map": {"contentType": "application/json, text/csv, image/png, application/octet-stream"}},
}}}}
"""The request bodies the routes read themselves; main.py adds the referenced schemas."""


def _register(state, response: Response, **submission) -> PanelPublic:
    panel, created = intake.submit_panel(state, **submission)
    response.status_code = status.HTTP_201_CREATED if created else status.HTTP_200_OK
    if created:
        return PanelPublic.of(panel, {})
    with state.db.read() as session:
        return PanelPublic.of(panel, crud.latest_jobs(session, [panel.id])[panel.id])


@router.post("", response_model=PanelPublic, status_code=status.HTTP_201_CREATED, dependencies=[WriteAccess],
             summary="Register a panel's defect map (JSON)", openapi_extra=JSON_BODY,
             responses={**_REPEAT, **_REGISTER_ERRORS})
async def register_panel(request: Request, state: StateDep, response: Response):
    body = await read_panel_json(request, state.settings.max_defects)
    return await run_in_threadpool(_register, state, response, serial=body.serial, lot=body.lot,
                                   geometry=body.geometry, data=body.defect_map.model_dump(exclude_none=True),
                                   fmt="json")


@router.post("/upload", response_model=PanelPublic, status_code=status.HTTP_201_CREATED,
             dependencies=[WriteAccess], summary="Register a panel's defect map (file: JSON, CSV or PNG mask)",
             openapi_extra=UPLOAD_BODY, responses={**_REPEAT, **_REGISTER_ERRORS})
async def upload_panel(request: Request, state: StateDep, response: Response):
    fields, data, filename, content_type = await read_panel_upload(request, state.settings.max_defects)
    fmt = intake.detect_format(data, declared=fields.format, filename=filename, content_type=content_type)
    return await run_in_threadpool(_register, state, response, serial=fields.serial, lot=fields.lot,
                                   geometry=fields.geometry, data=data, fmt=fmt)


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
