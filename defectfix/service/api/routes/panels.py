"""Panels: register a defect map (JSON body or file upload), read, list, request a correction.

The two registering routes declare no body parameter: FastAPI would read and parse a declared
body before the access check runs. They check the key first (a dependency), then stream the
body in through a :class:`~defectfix.service.bodies.StreamGuard` and parse it off the event
loop. Their request bodies are described in the OpenAPI document by ``openapi_extra``.
"""

from typing import Annotated, Literal

from fastapi import APIRouter, HTTPException, Path, Query, Request, Response, status
from fastapi.concurrency import run_in_threadpool
from fastapi.exceptions import RequestValidationError
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from starlette.datastructures import UploadFile

from ... import crud, intake
from ...bodies import MalformedBody, StreamGuard, decode_json, parse_multipart, read_body
from ...schemas import MAX_ID, MAX_PAGE, JobPublic, Name, PanelCreate, PanelPublic, PanelsPublic
from ...worker import queue_correction
from ..deps import ReadAccess, SessionDep, StateDep, WriteAccess
from ..responses import READ_ERRORS, WRITE_ERRORS, errors

router = APIRouter(prefix="/v1/panels", tags=["panels"], dependencies=[ReadAccess], responses=READ_ERRORS)

PanelId = Annotated[int, Path(ge=1, le=MAX_ID)]
_REGISTER_ERRORS = {**WRITE_ERRORS, **errors(400, 409, 415)}
_REPEAT = {200: {"model": PanelPublic, "description": "The same serial and map were registered before: "
                                                      "the stored record."}}
_MAP_MEDIA = {"json": "application/json", "csv": "text/csv", "png": "image/png"}


class PanelUploadFields(BaseModel):
    """The text fields of ``POST /v1/panels/upload`` (the file is ``defect_map``)."""

    model_config = ConfigDict(extra="forbid")

    serial: Name = Field(description="The panel's serial number.")
    lot: Name = Field(description="The production lot.")
    geometry: Name = Field("prototype", description="A geometry name from GET /v1/geometries.")
    format: Literal["json", "csv", "png"] | None = Field(
        None, description="The file's format; default from its name, media type or content.")


JSON_BODY = {"requestBody": {"required": True, "content": {"application/json": {
    "schema": {"$ref": "#/components/schemas/PanelCreate"}}}}}
UPLOAD_BODY = {"requestBody": {"required": True, "content": {"multipart/form-data": {
    "schema": {"$ref": "#/components/schemas/PanelUpload"},
    "encoding": {"defect_map": {"contentType": "application/json, text/csv, image/png, application/octet-stream"}},
}}}}
"""The request bodies the routes read themselves; main.py adds the referenced schemas."""


def _validation_error(error: ValidationError, prefix=("body",)) -> RequestValidationError:
    return RequestValidationError([{**e, "loc": (*prefix, *e["loc"])} for e in error.errors()])


def _panel_answer(state, response: Response, panel, created: bool) -> PanelPublic:
    response.status_code = status.HTTP_201_CREATED if created else status.HTTP_200_OK
    if created:
        return PanelPublic.of(panel, {})
    with state.db.read() as session:
        return PanelPublic.of(panel, crud.latest_jobs(session, [panel.id])[panel.id])


def _media_type(request: Request) -> str:
    return request.headers.get("content-type", "").split(";")[0].strip().lower()


def _unsupported(media: str, expected: str) -> HTTPException:
    return HTTPException(415, f"the body must be {expected}, got content-type {media or '(none)'!r}")


def _register_json(state, body: bytes, response: Response) -> PanelPublic:
    try:
        document = decode_json(body)
    except ValueError as exc:
        raise MalformedBody(str(exc)) from None
    try:
        panel = PanelCreate.model_validate(document)
    except ValidationError as exc:
        raise _validation_error(exc) from None
    record, created = intake.submit_panel(state, serial=panel.serial, lot=panel.lot, geometry=panel.geometry,
                                          data=panel.defect_map.model_dump(exclude_none=True), fmt="json")
    return _panel_answer(state, response, record, created)


@router.post("", response_model=PanelPublic, status_code=status.HTTP_201_CREATED, dependencies=[WriteAccess],
             summary="Register a panel's defect map (JSON)", openapi_extra=JSON_BODY,
             responses={**_REPEAT, **_REGISTER_ERRORS})
async def register_panel(request: Request, state: StateDep, response: Response):
    media = _media_type(request)
    if media != "application/json" and not media.endswith("+json"):
        raise _unsupported(media, "application/json")
    body = await read_body(request, StreamGuard(state.settings.max_defects))
    return await run_in_threadpool(_register_json, state, body, response)


def _register_upload(state, fields: PanelUploadFields, upload: UploadFile, response: Response) -> PanelPublic:
    data = upload.file.read()
    fmt = intake.detect_format(data, declared=fields.format, filename=upload.filename,
                               content_type=upload.content_type)
    panel, created = intake.submit_panel(state, serial=fields.serial, lot=fields.lot, geometry=fields.geometry,
                                         data=data, fmt=fmt)
    return _panel_answer(state, response, panel, created)


@router.post("/upload", response_model=PanelPublic, status_code=status.HTTP_201_CREATED,
             dependencies=[WriteAccess], summary="Register a panel's defect map (file: JSON, CSV or PNG mask)",
             openapi_extra=UPLOAD_BODY, responses={**_REPEAT, **_REGISTER_ERRORS})
async def upload_panel(request: Request, state: StateDep, response: Response):
    media = _media_type(request)
    if media != "multipart/form-data":
        raise _unsupported(media, "multipart/form-data")
    body = await read_body(request, StreamGuard(state.settings.max_defects))
    form = await parse_multipart(request, body)
    try:
        upload = form.get("defect_map")
        if not isinstance(upload, UploadFile):
            raise RequestValidationError([{"loc": ("body", "defect_map"), "type": "missing",
                                           "msg": "a file part named defect_map is required"}])
        texts = {k: v for k, v in form.multi_items() if k != "defect_map"}
        if any(not isinstance(v, str) for v in texts.values()):
            raise RequestValidationError([{"loc": ("body", k), "type": "string_type", "msg": "must be a text field"}
                                          for k, v in texts.items() if not isinstance(v, str)])
        if len(texts) != len(form.multi_items()) - 1:
            raise RequestValidationError([{"loc": ("body",), "type": "duplicate",
                                           "msg": "each form field may be given once"}])
        try:
            fields = PanelUploadFields.model_validate(texts)
        except ValidationError as exc:
            raise _validation_error(exc) from None
        return await run_in_threadpool(_register_upload, state, fields, upload, response)
    finally:
        await form.close()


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
