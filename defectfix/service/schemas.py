"""Request and response bodies, layered per entity: Base -> Create -> Public, plus a list wrapper.

Public models are built from stored records by their ``of`` class methods; links are paths on
this server.
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, StrictInt, StringConstraints

from .artifacts import ARTIFACT_MEDIA_TYPES
from .models import JOB_STATES
from .policy import Decision, PassFailPolicy

__all__ = [
    "Name", "ErrorPublic", "ValidationIssue", "ValidationErrorPublic", "HealthPublic", "ReadyPublic",
    "DefectEntry", "DefectMapDocument", "PanelBase", "PanelCreate", "PanelUploadFields", "PanelPublic", "PanelsPublic",
    "ClassificationPublic", "PolicyPublic", "CaseMetrics", "CorrectionResultPublic",
    "JobPublic", "JobsPublic", "LotYieldPublic", "LotsPublic", "GeometryPublic", "GeometriesPublic",
    "ClassYieldPublic", "PsnrHistogramPublic", "HeatmapPublic", "LotReportPublic",
    "MAX_PAGE", "MAX_ID", "MAX_PANEL_PX",
]

MAX_PAGE = 500
"""Largest page a list endpoint returns."""
MAX_ID = 2**31 - 1
"""Largest record id (ids are 32-bit integers in every database)."""
MAX_PANEL_PX = 65_535
"""Largest panel width or height a map may state (a geometry's panel must match it anyway)."""

Name = Annotated[str, StringConstraints(pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")]
"""Serials, lot names and geometry names: 1-64 letters, digits, '.', '_', '-' (starting alphanumeric)."""

JobStatus = Literal[JOB_STATES]
IsoClassName = Literal["I", "II", "III", "IV", "worse than IV"]


class ErrorPublic(BaseModel):
    """The body of every 4xx answer that is not a request validation error."""

    detail: str = Field(description="What is wrong, in words a user can act on.")
    error: str = Field(description="The error's kind, e.g. DefectMapError, GeometryError, NotFoundError.")


class ValidationIssue(BaseModel):
    loc: list[str | int] = Field(description="Where: e.g. ['body', 'defect_map', 'width'].")
    msg: str
    type: str
    input: int | float | str | bool | None = Field(
        None, description="The offending value, when it is a short scalar (never a NaN, an infinity or a "
                          "large structure).")


class ValidationErrorPublic(BaseModel):
    """The body of a 422 for a request that does not match the schema (FastAPI's validation)."""

    detail: list[ValidationIssue]


class HealthPublic(BaseModel):
    status: Literal["ok"] = "ok"
    version: str


class ReadyPublic(BaseModel):
    ready: bool
    checks: dict[str, str] = Field(description="Each check ('database', 'migrations', 'artifacts', "
                                               "'worker') and 'ok' or why it failed.")


# --------------------------------------------------------------------------------------------
# Panels
# --------------------------------------------------------------------------------------------


PanelSide = Annotated[StrictInt, Field(ge=1, le=MAX_PANEL_PX)]
PanelCoordinate = Annotated[StrictInt, Field(ge=0, le=MAX_PANEL_PX - 1)]


class DefectEntry(BaseModel):
    """One ISO 13406-2 defect: type 1 hot, 2 dead, 3 one sub-pixel stuck (channel and state)."""

    model_config = ConfigDict(extra="forbid")

    x: PanelCoordinate = Field(description="Pixel column, 0 .. width - 1.")
    y: PanelCoordinate = Field(description="Pixel row, 0 .. height - 1 (row 0 at the top).")
    # StrictInt ranges, not Literal[1, 2, 3]: a Literal would take true or 1.0 for 1
    type: Annotated[StrictInt, Field(ge=1, le=3)] = Field(description="1 hot, 2 dead, 3 stuck sub-pixel.")
    channel: Literal["r", "g", "b"] | Annotated[StrictInt, Field(ge=0, le=2)] | None = Field(
        None, description="Type 3 only (required there): r, g, b or 0..2.")
    state: Annotated[StrictInt, Field(ge=0, le=1)] | None = Field(
        None, description="Type 3 only (required there): 0 stuck off, 1 stuck on.")


class DefectMapDocument(BaseModel):
    """A defect map in the ``defectfix-defect-map`` JSON format (as ``defectfix defects simulate`` writes).

    ``width`` x ``height`` must be the geometry's panel size, and the list may hold at most
    three defects per pixel (and at most the service's ``max_defects``).
    """

    model_config = ConfigDict(extra="forbid")

    format: Literal["defectfix-defect-map"] = "defectfix-defect-map"
    version: Literal[1] = 1
    width: PanelSide = Field(description="Panel columns; must equal the geometry's display_width_px.")
    height: PanelSide = Field(description="Panel rows; must equal the geometry's display_height_px.")
    defects: list[DefectEntry]


class PanelBase(BaseModel):
    serial: Name = Field(description="The panel's serial number.")
    lot: Name = Field(description="The production lot.")
    geometry: Name = Field("prototype", description="A geometry name from GET /v1/geometries.")


class PanelCreate(PanelBase):
    """Register a panel: the defect map must match the geometry's panel size. Unknown fields are refused."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{
        "serial": "SN-0001", "lot": "LOT-2026-12", "geometry": "small",
        "defect_map": {"format": "defectfix-defect-map", "version": 1, "width": 160, "height": 90,
                       "defects": [{"x": 3, "y": 4, "type": 1}, {"x": 100, "y": 50, "type": 2},
                                   {"x": 20, "y": 80, "type": 3, "channel": "b", "state": 1}]}}]})

    defect_map: DefectMapDocument


class PanelUploadFields(PanelBase):
    """The text fields of ``POST /v1/panels/upload`` (the file part is ``defect_map``). Unknown fields are refused."""

    model_config = ConfigDict(extra="forbid")

    format: Literal["json", "csv", "png"] | None = Field(
        None, description="The file's format; default from its name, media type or content.")


class ClassificationPublic(BaseModel):
    iso_class: IsoClassName
    counts: dict[str, int]
    allowed: dict[str, dict[str, float]] = Field(description="Each class's limits scaled to the panel.")
    reasons: list[str]
    pixels: int


class PolicyPublic(BaseModel):
    """A stored pass/fail rule; decisions point at the rule they were made under."""

    id: int
    digest: str
    rule: PassFailPolicy

    @classmethod
    def of(cls, record) -> "PolicyPublic":
        return cls(id=record.id, digest=record.digest, rule=PassFailPolicy(**record.rule))


class CaseMetrics(BaseModel):
    pupil_offset_mm: tuple[float, float]
    image: str
    psnr_db: dict[str, float | None] = Field(description="Corrected retinal image vs 'panel' and 'ideal' "
                                                         "(null: identical, infinite PSNR).")
    ssim: dict[str, float | None]
    uncorrected_psnr_db: dict[str, float | None]
    solver: dict[str, str | int | float | None]
    certificate: dict | None = Field(None, description="How far the case's solve is proven from the "
                                     "optimum (within_db, rms_levels, certified, stopped_by, ...; "
                                     "null for jobs run before certificates).")


class CorrectionResultPublic(BaseModel):
    cases: list[CaseMetrics]
    artifact_case: int = Field(description="Index of the case the artifacts show.")
    certificate: dict | None = Field(None, description="Over the cases: certified (every solve proved its "
                                     "goal), worst_within_db, worst_rms_levels, stopped_by, max_iterations.")
    seconds: float


class JobPublic(BaseModel):
    id: int
    panel_id: int
    status: JobStatus
    attempts: int
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    error: str | None
    passed: bool | None = Field(description="The policy's decision on the corrected panel (null until done).")
    decision: Decision | None
    policy: PolicyPublic
    result: CorrectionResultPublic | None
    artifacts: dict[str, str] = Field(description="Artifact name -> download path (when succeeded).")
    links: dict[str, str]

    @classmethod
    def of(cls, job) -> "JobPublic":
        artifacts = ({name: f"/v1/jobs/{job.id}/artifacts/{name}" for name in ARTIFACT_MEDIA_TYPES}
                     if job.status == "succeeded" else {})
        return cls(id=job.id, panel_id=job.panel_id, status=job.status, attempts=job.attempts,
                   created_at=job.created_at, started_at=job.started_at, finished_at=job.finished_at,
                   error=job.error, passed=job.passed, decision=job.decision, policy=PolicyPublic.of(job.policy),
                   result=job.result, artifacts=artifacts,
                   links={"self": f"/v1/jobs/{job.id}", "panel": f"/v1/panels/{job.panel_id}"})


class JobsPublic(BaseModel):
    data: list[JobPublic]
    count: int


class PanelPublic(PanelBase):
    id: int
    revision: int = Field(description="1 for a serial's first map; each different map adds one.")
    width: int
    height: int
    map_digest: str = Field(description="SHA-256 of the canonical JSON map (same map, same digest).")
    created_at: datetime
    iso_class: IsoClassName
    classification: ClassificationPublic
    iso_pass: bool = Field(description="Passes on its ISO class alone, under iso_policy.")
    iso_policy: PolicyPublic
    latest_job: JobPublic | None = Field(description="The newest correction job, in any state.")
    decided_job: JobPublic | None = Field(description="The newest finished correction (its decision counts).")
    passes_after_correction: bool | None = Field(
        description="iso_pass, or the decided job passed; null while an ISO failure awaits its correction.")
    links: dict[str, str]

    @classmethod
    def of(cls, panel, jobs: dict) -> "PanelPublic":
        latest, decided = jobs.get("latest"), jobs.get("decided")
        after = True if panel.iso_pass else (decided.passed if decided is not None else None)
        return cls(id=panel.id, serial=panel.serial, lot=panel.lot, geometry=panel.geometry,
                   revision=panel.revision, width=panel.width, height=panel.height,
                   map_digest=panel.map_digest, created_at=panel.created_at, iso_class=panel.iso_class,
                   classification=panel.classification, iso_pass=panel.iso_pass,
                   iso_policy=PolicyPublic.of(panel.iso_policy),
                   latest_job=JobPublic.of(latest) if latest else None,
                   decided_job=JobPublic.of(decided) if decided else None,
                   passes_after_correction=after,
                   links={"self": f"/v1/panels/{panel.id}", "defect_map": f"/v1/panels/{panel.id}/defect-map",
                          "corrections": f"/v1/panels/{panel.id}/corrections",
                          "dashboard": f"/dashboard/panels/{panel.id}"})


class PanelsPublic(BaseModel):
    data: list[PanelPublic]
    count: int = Field(description="Panels matching the filters, over all pages.")


# --------------------------------------------------------------------------------------------
# Lots and geometries
# --------------------------------------------------------------------------------------------


class LotYieldPublic(BaseModel):
    """Yield of one lot over each serial's newest revision."""

    lot: str
    panels: int
    iso_pass: int = Field(description="Panels passing on their ISO class alone.")
    corrected_pass: int = Field(description="Panels passing on ISO class or after correction.")
    corrected_fail: int = Field(description="ISO failures whose correction failed the policy.")
    pending: int = Field(description="ISO failures with no finished correction yet.")
    iso_yield: float | None = Field(description="iso_pass / panels.")
    corrected_yield: float | None = Field(description="corrected_pass / panels.")
    by_class: dict[str, int] = Field(description="Panels per ISO 13406-2 class.")


class ClassYieldPublic(BaseModel):
    """One ISO class of a lot: how its panels fare on the class alone and after correction."""

    iso_class: IsoClassName
    panels: int
    iso_pass: int
    corrected_pass: int
    corrected_fail: int
    pending: int
    iso_yield: float | None
    corrected_yield: float | None


class PsnrHistogramPublic(BaseModel):
    """Worst retinal PSNR per corrected panel (over its cases), before and after correction."""

    edges_db: list[float] = Field(description="Bin edges; bin i is [edges[i], edges[i+1]).")
    before: list[int] = Field(description="Panels per bin: the defective panel, uncorrected.")
    after: list[int] = Field(description="Panels per bin: the corrected panel.")
    exact_before: int = Field(description="Panels whose every case is exact (infinite PSNR) uncorrected.")
    exact_after: int
    panels: int = Field(description="Corrected panels counted.")
    thresholds_db: list[float] = Field(description="The min_corrected_psnr_db of the policies the jobs were "
                                                   "decided under.")


class HeatmapPublic(BaseModel):
    """Defects per bin of panel position, summed over the lot's panels, per defect type."""

    bins_x: int
    bins_y: int
    panels: int
    counts: dict[Literal["hot", "dead", "stuck"], list[list[int]]] = Field(
        description="Per type (ISO 13406-2 type 1 hot, 2 dead, 3 stuck sub-pixel): bins_y rows of bins_x counts; "
                    "a defect at column x of a W-column panel is in column x * bins_x // W.")


class LotReportPublic(BaseModel):
    """A lot's figures for a yield engineer (each serial's newest revision)."""

    lot: str
    panels: int
    by_class: list[ClassYieldPublic]
    psnr: PsnrHistogramPublic
    heatmap: HeatmapPublic


class LotsPublic(BaseModel):
    data: list[LotYieldPublic]
    count: int


class GeometryPublic(BaseModel):
    name: str
    display_width_px: int
    display_height_px: int
    eye_box_mm: float
    perceived_resolution: tuple[float, float]

    @classmethod
    def of(cls, name, geometry) -> "GeometryPublic":
        return cls(name=name, display_width_px=geometry.display_width_px,
                   display_height_px=geometry.display_height_px, eye_box_mm=geometry.eye_box_mm,
                   perceived_resolution=tuple(geometry.perceived_resolution))


class GeometriesPublic(BaseModel):
    data: list[GeometryPublic]
    count: int
