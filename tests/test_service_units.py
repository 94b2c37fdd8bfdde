"""Service parts without a server: defect map intake (hypothesis), policy, settings, schema, worker seam."""

import json
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from defectfix.defects import ISO_CLASSES, WORSE_THAN_IV, Defect, DefectMap
from defectfix.errors import DefectfixError, DefectMapError, GeometryError
from defectfix.service.geometries import GeometryRegistry
from defectfix.service.intake import detect_format, read_defect_map
from defectfix.service.policy import PassFailPolicy

SMALL = GeometryRegistry().get("small")
CLASSES = (*ISO_CLASSES, WORSE_THAN_IV)
FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# --------------------------------------------------------------------------------------------
# Hypothesis: generated defect maps never crash classification
# --------------------------------------------------------------------------------------------

@st.composite
def defect_entries(draw, width, height):
    """Entries that are mostly valid, sometimes out of range or of a bad type, channel or state."""
    return Defect(
        draw(st.integers(-2, width + 1)), draw(st.integers(-2, height + 1)),
        draw(st.sampled_from([1, 2, 3, 3, 3, 0, 4])),
        draw(st.sampled_from([None, 0, 1, 2, "r", "g", "b", 3, "x"])),
        draw(st.sampled_from([None, 0, 1, 2])),
    )


@st.composite
def maps(draw):
    width, height = draw(st.integers(1, 48)), draw(st.integers(1, 48))
    return width, height, draw(st.lists(defect_entries(width, height), max_size=60))


@FAST
@given(maps())
def test_generated_maps_classify_or_raise_a_named_error(case):
    width, height, entries = case
    try:
        defects = DefectMap(width, height, entries)
    except DefectMapError:
        return
    result = defects.classify()
    assert result.iso_class in CLASSES
    counts = result.counts
    assert counts["type1"] + counts["type2"] + counts["type3"] == len(defects.defects)
    assert DefectMap.from_bytes(defects.to_bytes("json"), "json").classify() == result


@FAST
@given(st.integers(0, 2**32 - 1), st.floats(0, 0.05), st.booleans())
def test_generated_png_masks_of_the_panel_classify(seed, density, corrupt):
    rng = np.random.default_rng(seed)
    image = np.full((90, 160, 3), 128, np.uint8)
    stuck = rng.random(image.shape) < density
    image[stuck] = rng.choice(np.array([0, 255], np.uint8), size=int(stuck.sum()))
    if corrupt:
        image[rng.integers(90), rng.integers(160), rng.integers(3)] = rng.integers(1, 127)
    import imageio.v3 as iio

    data = iio.imwrite("<bytes>", image, extension=".png")
    try:
        defects = read_defect_map(data, "png", SMALL)
    except DefectMapError as error:
        assert corrupt and "not a defect mask" in str(error)
        return
    assert defects.classify().iso_class in CLASSES
    np.testing.assert_array_equal(defects.fixed_mask, image != 128)


json_values = st.recursive(st.none() | st.booleans() | st.integers() | st.floats(allow_nan=True) | st.text(),
                           lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(), inner, max_size=4),
                           max_leaves=20)


@FAST
@given(st.dictionaries(st.sampled_from(["width", "height", "defects", "format", "version", "x"]), json_values)
       | json_values)
def test_arbitrary_json_is_read_or_refused_by_name(document):
    decoded = [document] if isinstance(document, dict) else []  # what the JSON route passes on
    for data in (*decoded, json.dumps(document).encode()):
        try:
            read_defect_map(data, "json", SMALL)
        except DefectMapError:
            pass


@FAST
@given(st.binary(max_size=300), st.sampled_from(["json", "csv", "png"]))
def test_arbitrary_bytes_are_read_or_refused_by_name(data, fmt):
    try:
        defects = read_defect_map(data, fmt, SMALL)
    except DefectMapError:
        return
    assert (defects.width, defects.height) == (160, 90)


def test_csv_without_size_takes_the_geometry_and_with_another_size_is_refused():
    defects = DefectMap(160, 90, [Defect.hot(1, 1)])
    bare = b"x,y,type,channel,state\n1,1,1,,\n"
    assert read_defect_map(bare, "csv", SMALL) == defects
    other = DefectMap(200, 90, [Defect.hot(1, 1)]).to_bytes("csv")
    with pytest.raises(DefectMapError, match="200 x 90 panel but geometry 'small' has a 160 x 90"):
        read_defect_map(other, "csv", SMALL)


@pytest.mark.parametrize("kwargs, expected", [
    (dict(declared="PNG"), "png"), (dict(filename="a.csv"), "csv"), (dict(content_type="image/png"), "png"),
    (dict(data=b"\x89PNG\r\n\x1a\n..."), "png"), (dict(data=b'  {"width": 1}'), "json"), (dict(), "csv"),
])
def test_detect_format(kwargs, expected):
    data = kwargs.pop("data", b"x,y,type,channel,state\n")
    assert detect_format(data, **kwargs) == expected


def test_detect_format_refuses_an_unknown_declared_format():
    with pytest.raises(DefectMapError, match="unknown defect map format 'tiff'"):
        detect_format(b"", declared="tiff")


def test_unknown_geometry_names_the_known_ones():
    with pytest.raises(GeometryError, match="unknown geometry 'x'; known: prototype, small"):
        GeometryRegistry().get("x")


# --------------------------------------------------------------------------------------------
# Policy and settings
# --------------------------------------------------------------------------------------------

def _case(panel, ideal=None, pupil=(0.0, 0.0)):
    return {"pupil_offset_mm": list(pupil), "image": "astronaut", "psnr_db": {"panel": panel, "ideal": ideal}}


def test_policy_needs_the_threshold_at_every_pupil():
    policy = PassFailPolicy(min_corrected_psnr_db=40)
    assert policy.decide([_case(45.0), _case(None, pupil=(1, 0))]).passed
    decision = policy.decide([_case(45.0), _case(39.5, pupil=(1, 0))])
    assert not decision.passed and decision.worst_psnr_db == 39.5
    assert decision.reasons == ["pupil (1, 0) mm, image 'astronaut': corrected PSNR 39.50 dB < 40 dB against the panel"]
    assert PassFailPolicy(reference="ideal", min_corrected_psnr_db=20).decide([_case(50.0, ideal=21.0)]).passed
    assert not policy.decide([]).passed
    assert policy.decide([_case(None)]).worst_psnr_db is None


def test_policy_iso_classes_and_digest():
    policy = PassFailPolicy(iso_accept_class="III")
    assert [policy.iso_pass(c) for c in CLASSES] == [True, True, True, False, False]
    assert policy.digest() == PassFailPolicy(iso_accept_class="III").digest() != PassFailPolicy().digest()
    with pytest.raises(ValueError):
        PassFailPolicy(iso_accept_class="V")


def test_settings_from_environment_and_key_files(tmp_path, monkeypatch):
    from defectfix.service.core.config import Settings

    keys = tmp_path / "keys"
    keys.write_text("# write keys\nfile-key\n\n")
    monkeypatch.setenv("DEFECTFIX_API_KEYS", "a, b")
    monkeypatch.setenv("DEFECTFIX_API_KEYS_FILE", str(keys))
    monkeypatch.setenv("DEFECTFIX_READ_API_KEYS", "r")
    monkeypatch.setenv("DEFECTFIX_DATABASE_URL", "postgresql://u@h/db")
    monkeypatch.setenv("DEFECTFIX_POLICY__MIN_CORRECTED_PSNR_DB", "33.5")
    monkeypatch.setenv("DEFECTFIX_CORRECTION__PUPIL_OFFSETS_MM", "[[0, 0], [0.5, -0.5]]")
    s = Settings()
    assert s.key_roles == {"a": "write", "b": "write", "file-key": "write", "r": "read"}
    assert s.resolved_database_url == "postgresql+psycopg://u@h/db"
    assert s.policy.min_corrected_psnr_db == 33.5
    assert s.correction.pupil_offsets_mm == [(0.0, 0.0), (0.5, -0.5)]
    monkeypatch.setenv("DEFECTFIX_API_KEYS_FILE", str(tmp_path / "missing"))
    with pytest.raises(ValueError, match="cannot read API key file"):
        Settings()
    monkeypatch.delenv("DEFECTFIX_API_KEYS_FILE")
    monkeypatch.setenv("DEFECTFIX_CORRECTION__TEST_IMAGES", '["lena"]')
    with pytest.raises(ValueError, match="unknown test image"):
        Settings()


def test_migrations_create_exactly_the_models_tables(tmp_path):
    from alembic.autogenerate import compare_metadata
    from alembic.runtime.migration import MigrationContext

    from defectfix.service.core.db import Database
    from defectfix.service.models import Base

    db = Database(f"sqlite:///{tmp_path / 'x.db'}")
    db.upgrade()
    with db.engine.connect() as connection:
        assert compare_metadata(MigrationContext.configure(connection), Base.metadata) == []
    assert db.current_revision() == db.head_revision
    db.upgrade()  # idempotent
    db.dispose()


# --------------------------------------------------------------------------------------------
# The worker's executor seam: a Dask cluster runs the same job function
# --------------------------------------------------------------------------------------------

@pytest.mark.timeout(180)
def test_worker_runs_jobs_on_a_dask_cluster(tmp_path):
    distributed = pytest.importorskip("distributed")
    from defectfix.service import crud
    from defectfix.service.artifacts import ArtifactStore
    from defectfix.service.core.config import Settings
    from defectfix.service.core.db import Database
    from defectfix.service.core.state import ServiceState
    from defectfix.service.worker import Worker, queue_correction

    with distributed.LocalCluster(processes=False, n_workers=1, threads_per_worker=1,
                                  dashboard_address=None) as cluster:
        settings = Settings(data_dir=tmp_path, worker_backend="dask", dask_address=cluster.scheduler_address,
                            job_poll_s=0.05, correction={"iterations": 2, "pupil_offsets_mm": [[0, 0]],
                                                         "test_images": ["coffee"]})
        db = Database(settings.resolved_database_url)
        db.upgrade()
        artifacts = ArtifactStore(settings.resolved_artifacts_dir)
        worker = Worker(settings, db, artifacts)
        state = ServiceState(settings=settings, db=db, geometries=GeometryRegistry(), artifacts=artifacts,
                             policy=crud.ensure_policy(db, settings.policy), worker=worker)
        panel, _ = crud.register_panel(db, serial="D1", lot="L", geometry="small",
                                       defects=DefectMap(160, 90, [Defect.dead(5, 5)]), policy=state.policy)
        worker.start()
        try:
            job, created = queue_correction(state, panel.id)
            assert created and queue_correction(state, panel.id)[0].id == job.id
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline:
                with db.read() as session:
                    job = crud.get_job(session, job.id)
                if job.status in ("succeeded", "failed"):
                    break
                time.sleep(0.1)
        finally:
            worker.stop()
        db.dispose()
    assert job.status == "succeeded", job.error
    assert job.passed and job.result["cases"][0]["image"] == "coffee"
    assert artifacts.published_jobs() == [job.id]


def test_errors_are_defectfix_errors():
    from defectfix.service.errors import ConflictError, NotFoundError, status_code_of

    assert issubclass(ConflictError, DefectfixError) and status_code_of(ConflictError("x")) == 409
    assert status_code_of(NotFoundError("x")) == 404 and status_code_of(DefectMapError("x")) == 422


def test_private_reads_and_no_write_key(tmp_path):
    import warnings

    from defectfix.service.core.config import Settings
    from defectfix.service.main import create_app

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # starlette's notice about its httpx-based test client
        from fastapi.testclient import TestClient

    private = Settings(data_dir=tmp_path / "a", worker_backend="none", public_read=False, read_api_keys=["r"])
    with TestClient(create_app(private)) as client:
        assert client.get("/v1/lots").status_code == 401
        assert client.get("/dashboard").status_code == 401
        assert client.get("/v1/lots", headers={"X-API-Key": "r"}).status_code == 200
        assert client.get("/v1/health").status_code == 200  # liveness needs no key
        refused = client.post("/v1/panels", headers={"X-API-Key": "r"}, json={})
        assert refused.status_code == 403 and "no write API key is configured" in refused.json()["detail"]


def test_run_correction_corrects_one_panel_seen_from_every_pupil(tmp_path):
    """The job solves once per image over the configured pupils stacked (eye-box robust) and
    evaluates that one panel at each pupil; the artifact equals correct_panel on the stack."""
    from defectfix.optics import DisplayGeometry
    from defectfix.pipeline import correct_panel
    from defectfix.projection import build_eyebox_projection
    from defectfix.service.correction import _view, run_correction

    geometry = DisplayGeometry.prototype().replace(display_width_px=160, display_height_px=90)
    defects = DefectMap.simulate(160, 90, density_multiplier=50, seed=2)
    pupils = [[0.0, 0.0], [1.0, 0.0]]
    spec = {"geometry": geometry.to_dict(), "defect_map": defects.to_bytes("json"),
            "correction": {"pupil_offsets_mm": pupils, "test_images": ["coffee"], "iterations": 4,
                           "solver": "sart", "target": "panel", "solve_pupils": "configured"},
            "artifacts_dir": str(tmp_path / "artifacts"), "cache_dir": str(tmp_path / "cache")}
    out = run_correction(7, spec)
    assert [c["pupil_offset_mm"] for c in out["cases"]] == pupils
    stacked = build_eyebox_projection(geometry, pupils=np.array(pupils), cache_dir=tmp_path / "cache")
    expected = correct_panel(_view("coffee", geometry), defects, geometry, projection=stacked, iterations=4)
    saved = np.load(next((tmp_path / "artifacts").rglob("corrected.npy")))
    assert np.array_equal(saved, expected.corrected_panel)
    # the same panel seen from the second pupil: its PSNR is the stacked result's second pupil
    assert out["cases"][1]["psnr_db"]["panel"] == pytest.approx(
        expected.metrics["pupils"][1]["against_panel"]["corrected"]["psnr_db"])
