"""Correction jobs: status, result, artifacts."""

from typing import Annotated

from fastapi import APIRouter, Path, Query
from fastapi.responses import FileResponse

from ... import crud
from ...artifacts import ARTIFACT_MEDIA_TYPES
from ...errors import NotFoundError
from ...schemas import MAX_ID, MAX_PAGE, JobPublic, JobsPublic, JobStatus
from ..deps import ReadAccess, SessionDep, StateDep
from ..responses import READ_ERRORS, errors

router = APIRouter(prefix="/v1/jobs", tags=["jobs"], dependencies=[ReadAccess],
                   responses=READ_ERRORS)

JobId = Annotated[int, Path(ge=1, le=MAX_ID)]


@router.get("", response_model=JobsPublic, summary="List jobs (newest first)")
def list_jobs(
    session: SessionDep,
    status: JobStatus | None = None,
    panel_id: Annotated[int | None, Query(ge=1, le=MAX_ID)] = None,
    skip: Annotated[int, Query(ge=0, le=MAX_ID)] = 0,
    limit: Annotated[int, Query(ge=1, le=MAX_PAGE)] = 100,
):
    jobs, count = crud.list_jobs(session, status=status, panel_id=panel_id, skip=skip, limit=limit)
    return JobsPublic(data=[JobPublic.of(j) for j in jobs], count=count)


@router.get("/{job_id}", response_model=JobPublic, summary="A job's status and, when done, its result",
            responses=errors(404))
def read_job(job_id: JobId, session: SessionDep):
    return JobPublic.of(crud.get_job(session, job_id))


@router.get("/{job_id}/artifacts/{name}", response_class=FileResponse,
            summary="An artifact of a finished job: the corrected panel (PNG 16-bit, NPY float32), a "
                    "retinal image (PNG), or the panel's compiled correction (compiled.dfc, the firmware "
                    "table of docs/firmware-format.md) and its summary (compiled.dfc.json: size, PSNR "
                    "on the test images)",
            responses={**errors(404), 200: {"content": {"image/png": {},
                                                                      "application/octet-stream": {},
                                                                      "application/json": {}}}})
def read_artifact(job_id: JobId, name: str, session: SessionDep, state: StateDep):
    crud.get_job(session, job_id)
    path = state.artifacts.file(job_id, name)
    if path is None:
        raise NotFoundError(f"job {job_id} has no artifact {name!r} (artifacts: "
                            f"{', '.join(ARTIFACT_MEDIA_TYPES)}; only finished jobs have them)")
    return FileResponse(path, media_type=ARTIFACT_MEDIA_TYPES[name], filename=f"job{job_id}-{name}")
