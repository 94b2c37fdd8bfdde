"""The correction job's compiled-correction artifact, through a real uvicorn server on 127.0.0.1.

Oracles: the downloaded operator equals :func:`defectfix.compile_correction` for the P the job
solves for (the configured pupils stacked), computed here; its summary's size is that file's;
its 'defective' PSNR equals the job's own uncorrected metric (a separate code path: the job's
per-pupil cases), and the compiled step improves on it.
"""


import numpy as np
import pytest

from defectfix.compiled import CompiledCorrection, compile_correction
from defectfix.defects import DefectMap
from defectfix.optics import DisplayGeometry
from defectfix.pupils import projection_for
from service_helpers import WRITE, register, running_service, small_map, wait_job

pytestmark = pytest.mark.timeout(300)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with running_service(tmp_path_factory.mktemp("service-compiled"),
                         env={"DEFECTFIX_CORRECTION__COMPILED": "true"}) as srv:
        yield srv


def test_a_correction_job_publishes_the_compiled_operator_with_size_and_psnr(server, tmp_path):
    defects = small_map(10, seed=21)
    with server.client() as client:
        panel = register(client, "C-0001", "LOT-C", defects).json()
        job = client.post(f"/v1/panels/{panel['id']}/corrections", headers=WRITE).json()
        done = wait_job(client, job["id"])
        assert done["status"] == "succeeded", done
        assert {"compiled.dfc", "compiled.dfc.json"} <= set(done["artifacts"])
        blob = client.get(done["artifacts"]["compiled.dfc"])
        answer = client.get(done["artifacts"]["compiled.dfc.json"])
    assert blob.status_code == 200 and blob.headers["content-type"] == "application/octet-stream"
    assert answer.headers["content-type"] == "application/json"
    summary = answer.json()
    (tmp_path / "compiled.dfc").write_bytes(blob.content)
    operator = CompiledCorrection.load(tmp_path / "compiled.dfc", panel_shape=(90, 160))

    # The server's test settings solve for the pupils (0, 0) and (1, 0) mm at once.
    geometry = DisplayGeometry.prototype().replace(display_width_px=160, display_height_px=90, name="small")
    projection = projection_for(geometry, [(0.0, 0.0), (1.0, 0.0)])
    compiled = compile_correction(projection, defects)
    expected = CompiledCorrection.load(compiled.save(tmp_path / "expected.dfc"))  # the default table
    assert operator.operator_shape == tuple(projection.matrix.shape)
    assert compiled.nnz == summary["nnz"] and operator.nnz == expected.nnz == summary["file_nnz"]
    frame = np.random.default_rng(2).random((90, 160, 3)).astype(np.float32)
    np.testing.assert_allclose(operator.apply(frame), expected.apply(frame), atol=1e-6, rtol=0)
    assert summary["file_bytes"] == len(blob.content)
    assert summary["size_vs_p"] == pytest.approx(compiled.nbytes / summary["p_bytes"])

    scores = summary["psnr_db"]["astronaut"]
    uncorrected = [case["uncorrected_psnr_db"]["panel"] for case in done["result"]["cases"]]
    assert scores["defective"] == pytest.approx(np.mean(uncorrected), abs=1e-3)
    assert scores["compiled + 0"] > scores["defective"] + 3
    assert summary["worst_pupil_psnr_db"]["astronaut"]["defective"] == pytest.approx(min(uncorrected), abs=1e-3)


def test_a_job_without_defects_has_an_empty_operator(server):
    with server.client() as client:
        panel = register(client, "C-0002", "LOT-C", DefectMap(160, 90)).json()
        job = client.post(f"/v1/panels/{panel['id']}/corrections", headers=WRITE).json()
        done = wait_job(client, job["id"])
        assert done["status"] == "succeeded", done
        summary = client.get(done["artifacts"]["compiled.dfc.json"]).json()
    assert summary["nnz"] == 0 and summary["defective_subpixels"] == 0
    assert summary["psnr_db"]["astronaut"]["defective"] is None  # identical images: infinite PSNR, as null
