"""Liveness and readiness."""

from fastapi import APIRouter
from fastapi.responses import JSONResponse

from .... import __version__
from ...schemas import HealthPublic, ReadyPublic
from ..deps import StateDep

router = APIRouter(prefix="/v1", tags=["health"])


@router.get("/health", response_model=HealthPublic, summary="Liveness: the process answers")
def health():
    return HealthPublic(version=__version__)


@router.get("/ready", response_model=ReadyPublic, summary="Readiness: database, schema, artifacts, worker",
            responses={503: {"model": ReadyPublic, "description": "Some check failed."}})
def ready(state: StateDep):
    report = state.readiness()
    return JSONResponse(report.model_dump(), status_code=200 if report.ready else 503)
