"""``--headroom`` at every entry point (CLI correct / demo, batch, the service, bundles): H = 0 is
the output without the option bit for bit, H > 0 dims the content, a bad H is one clear error.

The oracle of H > 0 is ``correct_panel`` on content the test dims itself (a hand-made
``(1 - H) m0``), not the headroom code."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from defectfix.defects import DefectMap
from defectfix.images import save_png16
from defectfix.optics import DisplayGeometry

from conftest import run_cli, smooth_view
from spec_helpers import fixed_sart


run = run_cli


def _one_error_line(proc, *fragments):
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("defectfix: error:"), proc.stderr
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


#: the pre-certificate default: exactly N SART iterations (the oracles below run the same)
FIXED_SART = ("--solver", "sart", "--within-db", 0, "--within-rms", 0, "--iterations")


@pytest.fixture(scope="module")
def panel_files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("headroom_cli")
    geometry = DisplayGeometry.prototype().replace(display_width_px=160, display_height_px=90)
    geometry.to_file(folder / "small.toml")
    save_png16(folder / "view.png", smooth_view())
    DefectMap.simulate(160, 90, density_multiplier=100, seed=1).write(folder / "map.json")
    return folder


def _correct(folder, out, *extra):
    run("correct", "--image", folder / "view.png", "--defects", folder / "map.json", "--geometry",
        folder / "small.toml", *FIXED_SART, 4, "--no-figures", "--out", folder / out, *extra)
    return np.load(folder / out / "corrected.npy"), json.loads((folder / out / "metrics.json").read_text())


def test_cli_correct_headroom_zero_is_the_output_without_the_option(panel_files):
    plain, plain_metrics = _correct(panel_files, "plain")
    zero, zero_metrics = _correct(panel_files, "zero", "--headroom", 0)
    np.testing.assert_array_equal(zero, plain)
    assert zero_metrics["against_panel"] == plain_metrics["against_panel"]
    assert zero_metrics["headroom"] == {"fraction": 0.0, "peak": 1.0}


def test_cli_correct_headroom_dims_the_content(panel_files):
    from defectfix.images import load_image
    from defectfix.pipeline import correct_panel
    from defectfix.resample import resample_view

    dimmed, metrics = _correct(panel_files, "dimmed", "--headroom", 0.1)
    assert metrics["headroom"] == {"fraction": 0.1, "peak": pytest.approx(0.9)}
    # oracle: correct_panel on the view and its resampled panel dimmed by hand
    geometry = DisplayGeometry.from_file(panel_files / "small.toml")
    view = load_image(panel_files / "view.png")
    defects = DefectMap.read(panel_files / "map.json", width=160, height=90)
    panel = resample_view(view, geometry)
    expected = correct_panel(view * np.float32(0.9), defects, geometry, panel=panel * np.float32(0.9), spec=fixed_sart(4, target="panel")).corrected_panel
    np.testing.assert_allclose(dimmed, expected, atol=1e-6)


@pytest.mark.parametrize("value, fragment", [("5", "5 % is 0.05"), ("-0.1", "[0, 0.5]"), ("nan", "headroom")])
def test_cli_correct_and_demo_refuse_a_bad_headroom_in_one_line(panel_files, value, fragment):
    proc = run("correct", "--image", panel_files / "view.png", "--defects", panel_files / "map.json",
               "--geometry", panel_files / "small.toml", "--headroom", value, "--out", panel_files / "bad",
               check=False)
    _one_error_line(proc, "headroom", fragment)
    assert not (panel_files / "bad").exists()  # refused before any work
    proc = run("demo", "--headroom", value, "--out", panel_files / "bad_demo", check=False)
    _one_error_line(proc, "headroom", fragment)


# ------------------------------------------------------------------------------ the service


def _service_spec(tmp_path, geometry, defects, **correction):
    return {"geometry": geometry.to_dict(), "defect_map": defects.to_bytes("json"),
            "correction": {"pupil_offsets_mm": [[0.0, 0.0], [0.5, 0.0]], "test_images": ["coffee"],
                           "iterations": 3, "solver": "sart", "target": "panel", "solve_pupils": "configured",
                           **correction},
            "artifacts_dir": str(tmp_path / "artifacts"), "cache_dir": str(tmp_path / "cache")}


def _artifact(tmp_path, job_id):
    return np.load(next((tmp_path / "artifacts").rglob(f"{job_id}/corrected.npy")))


def test_service_job_headroom_zero_is_the_job_without_it_and_h_dims(tmp_path):
    from defectfix.pipeline import correct_panel, pupil_metrics
    from defectfix.projection import build_eyebox_projection, build_projection
    from defectfix.resample import resample_view
    from defectfix.service.core.config import CorrectionSettings
    from defectfix.service.correction import _view, run_correction

    assert CorrectionSettings().headroom == 0.0
    geometry = DisplayGeometry.prototype().replace(display_width_px=160, display_height_px=90)
    defects = DefectMap.simulate(160, 90, density_multiplier=50, seed=2)
    without = run_correction(1, _service_spec(tmp_path, geometry, defects))
    zero = run_correction(2, _service_spec(tmp_path, geometry, defects, headroom=0.0))

    def results(out):  # everything but the solve's wall time
        return [{**case, "solver": {k: v for k, v in case["solver"].items() if k != "seconds"}}
                for case in out["cases"]]

    assert results(zero) == results(without)
    np.testing.assert_array_equal(_artifact(tmp_path, 2), _artifact(tmp_path, 1))
    dimmed = run_correction(3, _service_spec(tmp_path, geometry, defects, headroom=0.1))
    # oracle: correct_panel on content dimmed by hand, scored against the dimmed references
    view = _view("coffee", geometry) * np.float32(0.9)
    stacked = build_eyebox_projection(geometry, pupils=np.array([[0.0, 0.0], [0.5, 0.0]]),
                                      cache_dir=tmp_path / "cache")
    expected = correct_panel(view, defects, geometry, projection=stacked,
                             panel=resample_view(_view("coffee", geometry), geometry) * np.float32(0.9), spec=fixed_sart(3))
    np.testing.assert_allclose(_artifact(tmp_path, 3), expected.corrected_panel, atol=1e-6)
    second = build_projection(geometry, pupil_offset_mm=(0.5, 0.0), cache_dir=tmp_path / "cache")
    m = pupil_metrics(view, geometry, second, {"defect_free": expected.panel, "defective": expected.defective_panel,
                                               "corrected": expected.corrected_panel})
    assert dimmed["cases"][1]["psnr_db"]["ideal"] == pytest.approx(m["against_ideal"]["corrected"]["psnr_db"],
                                                                   abs=1e-3)
    assert dimmed["cases"][1]["psnr_db"]["panel"] == pytest.approx(m["against_panel"]["corrected"]["psnr_db"],
                                                                   abs=1e-3)


@pytest.mark.parametrize("value", [5, -0.01, float("nan")])
def test_service_settings_refuse_a_bad_headroom(value, tmp_path):
    from pydantic import ValidationError

    from defectfix.service.core.config import CorrectionSettings, Settings

    with pytest.raises(ValidationError, match="headroom must be a fraction"):
        CorrectionSettings(headroom=value)
    proc = subprocess.run([sys.executable, "-m", "defectfix", "serve", "--data-dir", tmp_path],
                          capture_output=True, text=True, timeout=120,
                          env={**os.environ, "DEFECTFIX_CORRECTION__HEADROOM": str(value)})
    _one_error_line(proc, "bad service settings", "correction.headroom", "headroom must be a fraction")
    assert Settings(correction={"headroom": 0.05}).correction.headroom == 0.05


# ------------------------------------------------------------------------------ batch


def _batch(folder, out, *extra):
    run("batch", folder / "lot", "--geometry", folder / "small.toml", "--test-images", "coffee", *FIXED_SART, 3,
        "--serial", "--out", folder / out, *extra)
    panel = np.load(next((folder / out / "panels" / "p1").rglob("corrected.npy")))
    return panel, (folder / out / "summary.csv").read_text()


def test_batch_headroom_zero_is_the_batch_without_it_and_h_is_recorded(panel_files):
    import csv
    import io

    (panel_files / "lot").mkdir(exist_ok=True)
    DefectMap.simulate(160, 90, density_multiplier=100, seed=2).write(panel_files / "lot" / "p1.json")
    plain, plain_csv = _batch(panel_files, "batch_plain")
    zero, zero_csv = _batch(panel_files, "batch_zero", "--headroom", 0)
    np.testing.assert_array_equal(zero, plain)
    assert zero_csv == plain_csv
    assert csv.DictReader(io.StringIO(plain_csv)).__next__()["headroom"] == "0.000"
    # H = 0 is the spec without headroom: the same resume keys
    from defectfix.batch import BatchSettings

    assert BatchSettings(spec=fixed_sart(3, headroom=0.0)).key_text() == BatchSettings(spec=fixed_sart(3)).key_text()

    def keys(out):
        return [j["key"] for j in json.loads((panel_files / out / "manifest.json").read_text())["jobs"]]

    assert keys("batch_zero") == keys("batch_plain")
    dimmed, dimmed_csv = _batch(panel_files, "batch_dim", "--headroom", 0.1)
    row = csv.DictReader(io.StringIO(dimmed_csv)).__next__()
    assert row["headroom"] == "0.100" and row["status"] == "ok"
    manifest = json.loads((panel_files / "batch_dim" / "manifest.json").read_text())
    assert manifest["settings"]["spec"]["headroom"] == 0.1
    assert keys("batch_dim") != keys("batch_plain")  # another H is another job
    # oracle: correct_panel on content dimmed by hand
    from defectfix.pipeline import correct_panel
    from defectfix.resample import resample_view

    geometry = DisplayGeometry.from_file(panel_files / "small.toml")
    defects = DefectMap.read(panel_files / "lot" / "p1.json", width=160, height=90)
    metrics = json.loads(next((panel_files / "batch_dim" / "panels" / "p1").rglob("metrics.json")).read_text())
    assert metrics["headroom"] == {"fraction": 0.1, "peak": pytest.approx(0.9)}
    from defectfix.batch.jobs import load_views

    view = load_views(test_images="coffee", geometry=geometry)["coffee"]
    expected = correct_panel(view * np.float32(0.9), defects, geometry,
                             panel=resample_view(view, geometry) * np.float32(0.9), spec=fixed_sart(3)).corrected_panel
    np.testing.assert_allclose(dimmed, expected, atol=1e-6)


def test_batch_refuses_a_bad_headroom_in_one_line(panel_files):
    (panel_files / "lot").mkdir(exist_ok=True)
    proc = run("batch", panel_files / "lot", "--headroom", 5, "--out", panel_files / "batch_bad", check=False)
    _one_error_line(proc, "headroom", "5 % is 0.05")
    assert not (panel_files / "batch_bad").exists()
