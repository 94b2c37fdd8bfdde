"""Eye-box-robust and localized correction (beyond the seed): checked against hand-built problems."""

import numpy as np
import pytest
import scipy.sparse as sp

import solvers
from defectfix.defects import Defect, DefectMap
from defectfix.errors import DefectfixError, ProjectionError
from defectfix.eyebox import eyebox_psnr
from defectfix.pipeline import correct_panel, lit_region, localized_pixels
from defectfix.projection import build_eyebox_projection, build_projection
from defectfix.pupils import parse_pupils as parse_spec
from defectfix.resample import resample_view

from conftest import smooth_view
from spec_helpers import fixed_sart
from defectfix.spec import CorrectionSpec


@pytest.fixture(scope="module")
def defects():
    return DefectMap.simulate(160, 90, density_multiplier=30, seed=5)


def test_stacked_correction_equals_hand_built_concatenated_problem(small_geometry, defects):
    offsets = [(-1.0, 0.5), (0.0, 0.0), (1.2, -0.8)]
    weights = np.array([0.5, 1.0, 2.0])
    stacked = build_eyebox_projection(small_geometry, pupils=offsets, weights=weights, retina_shape=(30, 50))
    view = smooth_view()
    result = correct_panel(view, defects, small_geometry, projection=stacked, spec=fixed_sart(12))

    # By hand: per-pupil P on its lit region (what the metrics measure) scaled by sqrt(w),
    # concatenated; target P_k m0 scaled alike.
    m0 = resample_view(view, small_geometry).reshape(-1, 3)
    blocks = []
    for o in offsets:
        block = build_projection(small_geometry, pupil_offset_mm=o, retina_shape=(30, 50))
        rows, cols = lit_region(block)
        grid = np.arange(30 * 50).reshape(30, 50)[rows, cols].ravel()
        blocks.append(block.matrix[grid])
    matrix = sp.csr_array(sp.vstack([np.sqrt(w) * b for w, b in zip(weights, blocks)]), dtype=np.float32)
    target = matrix @ m0
    mask = defects.fixed_mask.reshape(-1, 3)
    values = defects.fixed_values.reshape(-1, 3)
    problem = solvers.Problem(matrix, target, mask, values)
    x0 = np.where(mask, values, m0)
    expected = solvers.solve(problem, method="sart", x0=x0, max_iter=12, tol=0).x
    assert np.allclose(result.corrected_panel.reshape(-1, 3), expected, atol=2e-5)
    assert len(result.metrics["pupils"]) == 3
    assert result.metrics["worst_pupil_psnr_db_corrected"] == min(
        p["against_panel"]["corrected"]["psnr_db"] for p in result.metrics["pupils"])


@pytest.mark.parametrize("radius", [0.3, 1.0])
def test_localized_correction_never_changes_pixels_outside_its_radius(small_geometry, radius):
    few = DefectMap(160, 90, (Defect.dead(40, 45), Defect.hot(120, 20), Defect.stuck(90, 70, 2, 1)))
    projection = build_projection(small_geometry, retina_shape=(30, 50))
    result = correct_panel(smooth_view(), few, small_geometry, projection=projection, spec=fixed_sart(20, localize_radius_ei=radius))
    free = localized_pixels(few, small_geometry, radius)
    assert 0 < free.mean() < 1
    assert np.array_equal(result.corrected_panel[~free], result.defective_panel[~free])
    assert not np.array_equal(result.corrected_panel[free], result.defective_panel[free])
    assert result.metrics["solver"]["free_pixels"] == free.sum()
    # Independent distance check: a pixel is free iff within radius * Delta w_s of a defect (mm).
    pitch = small_geometry.pixel_pitch_mm[0]
    rows, cols = np.mgrid[0:90, 0:160]
    reach = radius * small_geometry.elemental_image_pitch_mm
    near = np.zeros((90, 160), bool)
    for x, y in [(40, 45), (120, 20), (90, 70)]:
        near |= np.hypot((cols - x) * pitch, (rows - y) * pitch) <= reach
    assert np.array_equal(free, near)


def test_localized_with_infinite_reach_equals_full_correction(small_geometry, defects):
    projection = build_projection(small_geometry, retina_shape=(30, 50))
    full = correct_panel(smooth_view(), defects, small_geometry, projection=projection, spec=fixed_sart(10))
    local = correct_panel(smooth_view(), defects, small_geometry, projection=projection, spec=fixed_sart(10, localize_radius_ei=1e3))
    assert np.allclose(full.corrected_panel, local.corrected_panel, atol=1e-5)
    with pytest.raises(DefectfixError, match="localize radius"):
        correct_panel(smooth_view(), defects, small_geometry, projection=projection, spec=CorrectionSpec(localize_radius_ei=-1))


def test_eyebox_psnr_of_the_reference_is_infinite_and_of_defects_finite(small_geometry, defects):
    evaluation = build_eyebox_projection(small_geometry, pupils=4, retina_shape=(30, 50))
    m0 = resample_view(smooth_view(), small_geometry)
    broken = np.where(defects.fixed_mask, defects.fixed_values, m0)
    scores = eyebox_psnr({"reference": m0, "broken": broken}, m0, evaluation)
    assert np.all(np.isinf(scores["reference"]))
    assert np.all(np.isfinite(scores["broken"])) and scores["broken"].shape == (4,)


def parse_pupils(spec, geometry):
    """Pupil centres (K, 2) of a spec, as the eye-box code uses them."""
    return parse_spec(spec).offsets_mm(geometry)


def test_parse_pupils(small_geometry):
    assert parse_pupils("center", small_geometry).tolist() == [[0.0, 0.0]]
    grid = parse_pupils("grid:3x3", small_geometry)
    assert grid.shape == (9, 2)
    reach = (small_geometry.eye_box_mm - small_geometry.pupil_diameter_mm) / 2
    assert np.abs(grid).max() == pytest.approx(reach, rel=1e-6)
    assert parse_pupils("0,0; 1.5,-0.5", small_geometry).tolist() == [[0, 0], [1.5, -0.5]]
    for bad in ("grid:3x2", "grid:x", "1,2,3", ""):
        with pytest.raises(ProjectionError):
            parse_pupils(bad, small_geometry)
