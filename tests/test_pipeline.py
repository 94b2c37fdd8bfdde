"""correct_panel end to end on a small geometry, checked against independent references."""

import math

import numpy as np
import pytest

from defectfix.defects import Defect, DefectMap
from defectfix.errors import DefectfixError, DefectMapError
from defectfix.pipeline import correct_panel, lit_region, magnifier_view
from defectfix.projection import build_projection

from conftest import smooth_view
from spec_helpers import fixed_sart
from defectfix.spec import CorrectionSpec


@pytest.fixture(scope="module")
def small_case(small_geometry):
    projection = build_projection(small_geometry, retina_shape=(60, 100))
    defects = DefectMap.simulate(160, 90, density_multiplier=100, seed=3)
    return small_geometry, projection, defects


def test_correction_improves_the_retinal_image_and_keeps_defects_fixed(small_case):
    geometry, projection, defects = small_case
    result = correct_panel(smooth_view(), defects, geometry, projection=projection, spec=fixed_sart(60))
    against = result.metrics["against_panel"]
    assert against["corrected"]["psnr_db"] > against["defective"]["psnr_db"] + 3.0
    mask = defects.fixed_mask
    assert np.array_equal(result.corrected_panel[mask], defects.fixed_values[mask])
    assert result.corrected_panel.min() >= 0 and result.corrected_panel.max() <= 1
    assert result.corrected_panel.dtype == np.float32 and result.corrected_panel.shape == (90, 160, 3)
    # The four retinal images are P applied to the three panels (and the ideal view).
    P = projection.matrix
    for key, panel in [("defect_free", result.panel), ("defective", result.defective_panel),
                       ("corrected", result.corrected_panel)]:
        expected = (P @ panel.reshape(-1, 3).astype(np.float64)).reshape(60, 100, 3)
        assert np.allclose(result.retina[key], expected, atol=1e-5)
    assert result.metrics["solver"]["iterations"] <= 60
    assert result.metrics["defects"]["iso_class"] == "worse than IV"


def test_ideal_target_is_accepted_and_reported(small_case):
    geometry, projection, defects = small_case
    result = correct_panel(smooth_view(), defects, geometry, projection=projection, spec=fixed_sart(5, target="ideal"))
    assert result.metrics["target"] == "ideal"
    with pytest.raises(DefectfixError, match="target must be one of"):
        correct_panel(smooth_view(), defects, geometry, projection=projection, spec=CorrectionSpec(target="retina"))


def test_defect_free_panel_needs_no_correction(small_case):
    geometry, projection, _ = small_case
    clean = DefectMap(160, 90, ())
    result = correct_panel(smooth_view(), clean, geometry, projection=projection, spec=fixed_sart(3))
    assert np.allclose(result.corrected_panel, result.panel, atol=1e-6)


def test_wrong_panel_size_is_rejected(small_case):
    geometry, projection, _ = small_case
    with pytest.raises(DefectMapError, match="160 x 90"):
        correct_panel(smooth_view(), DefectMap(1280, 720, ()), geometry, projection=projection)


def test_magnifier_baseline_psnr_is_the_mse_of_the_defects():
    """Independent: a magnifier shows the defective panel itself, so its MSE is the stuck values'."""
    view = np.full((90, 160, 3), 0.25, dtype=np.float32)
    defects = DefectMap(160, 90, (Defect.hot(3, 4), Defect.dead(10, 20), Defect.stuck(5, 5, 1, 1)))
    clean, defective = magnifier_view(view, defects)
    assert np.allclose(clean, 0.25)
    mse = (3 * 0.75 ** 2 + 3 * 0.25 ** 2 + 0.75 ** 2) / (90 * 160 * 3)
    from defectfix.metrics import psnr

    assert psnr(clean, defective) == pytest.approx(10 * math.log10(1 / mse), rel=1e-4)


def test_lit_region_covers_only_fully_seen_samples(small_case):
    _, projection, _ = small_case
    rows, cols = lit_region(projection)
    sums = np.asarray(projection.matrix.sum(axis=1)).reshape(projection.retina_shape)
    assert sums[rows, cols].mean() > 0.99
    assert 0 < (rows.stop - rows.start) < 60 and 0 < (cols.stop - cols.start) < 100


def test_precomputed_panel_gives_the_same_correction(small_case):
    from defectfix.resample import resample_view

    geometry, projection, defects = small_case
    view = smooth_view()
    plain = correct_panel(view, defects, geometry, projection=projection, spec=fixed_sart(5))
    given = correct_panel(view, defects, geometry, projection=projection,
                          panel=resample_view(view, geometry), spec=fixed_sart(5))
    assert np.array_equal(plain.corrected_panel, given.corrected_panel)
    with pytest.raises(DefectfixError, match="panel must have shape"):
        correct_panel(view, defects, geometry, projection=projection, panel=np.zeros((4, 4, 3)))


def test_metrics_records_match_the_json_layout_and_an_independent_psnr(small_case):
    import json

    from defectfix.metrics import ImageQuality, RetinalMetrics
    from defectfix.report import json_safe

    geometry, projection, defects = small_case
    result = correct_panel(smooth_view(), defects, geometry, projection=projection, spec=fixed_sart(8))
    seen = result.retinal_metrics
    assert isinstance(seen, RetinalMetrics) and result.retinal_metrics_per_pupil == (seen,)
    # attributes, keys and the metrics.json dict all say the same
    assert seen.against_panel.corrected.psnr_db == seen["against_panel"]["corrected"]["psnr_db"] \
        == result.metrics["against_panel"]["corrected"]["psnr_db"]
    assert seen.to_dict()["against_ideal"] == result.metrics["against_ideal"]
    assert seen["region"] == result.metrics["region"]
    assert set(seen.against_panel) == {"defective", "corrected"}
    assert result.magnifier_metrics.to_dict() == result.metrics["magnifier"]
    # PSNR by its definition (peak 1) over the lit region, not through the library
    box = lit_region(projection)
    ref, test = result.retina["defect_free"][box], result.retina["corrected"][box]
    mse = np.mean((ref.astype(np.float64) - test.astype(np.float64)) ** 2)
    assert seen.against_panel.corrected.psnr_db == pytest.approx(10 * math.log10(1 / mse), rel=1e-9)
    # records serialise through json_safe, with inf (identical images) as null
    assert json.loads(json.dumps(json_safe(seen))) == json.loads(json.dumps(json_safe(seen.to_dict())))
    assert json_safe({"q": ImageQuality(math.inf, 1.0)}) == {"q": {"psnr_db": None, "ssim": 1.0}}
    # the solve's time split into iterations and one-time set-up
    t = result.timings_s
    assert 0 < t["iterations"] <= t["solve"]
    assert t["kernel_setup"] == pytest.approx(t["operator_setup"] + t["solve"] - t["iterations"])
    history = result.solver_result.history
    assert t["iterations"] == pytest.approx(
        (history[-1]["elapsed_s"] - history[0]["elapsed_s"]) / (len(history) - 1) * len(history))


def test_solver_and_target_checks():
    from defectfix.spec import TARGETS, check_solver, check_target

    assert TARGETS == ("panel", "ideal")
    assert check_target("ideal") == "ideal" and check_solver("sart") == "sart"
    with pytest.raises(DefectfixError, match="target must be one of"):
        check_target("retina")
    with pytest.raises(DefectfixError, match="available: .*sart"):
        check_solver("magic")


def test_solver_operator_is_made_once_per_projection(small_case):
    from defectfix.pipeline import solver_operator

    geometry, projection, _ = small_case
    op = solver_operator(projection)
    assert solver_operator(projection) is op
    assert not hasattr(projection, "operator")  # the optics layer does not pick solver kernels
    assert op.shape == projection.matrix.shape
    other = build_projection(geometry, retina_shape=(30, 50))
    assert solver_operator(other) is not op
    x = np.random.default_rng(0).random((projection.matrix.shape[1], 3)).astype(np.float32)
    np.testing.assert_allclose(np.asarray(op.matvec(x)), projection.matrix @ x, rtol=1e-5, atol=1e-6)


def test_magnifier_metrics_are_scikit_images_on_the_magnifier_views(small_case):
    """The cached-reference shortcut against the full computation on the same arrays."""
    from skimage.metrics import peak_signal_noise_ratio, structural_similarity

    geometry, projection, defects = small_case
    view = smooth_view()
    result = correct_panel(view, defects, geometry, projection=projection, spec=fixed_sart(2))
    clean, defective = (a.astype(np.float64) for a in magnifier_view(view, defects))
    assert result.metrics["magnifier"]["psnr_db"] == pytest.approx(
        peak_signal_noise_ratio(clean, defective, data_range=1.0), abs=1e-9)
    assert result.metrics["magnifier"]["ssim"] == pytest.approx(
        structural_similarity(clean, defective, data_range=1.0, channel_axis=-1), abs=1e-10)
    # the cache is per view content: another view gets its own clean image
    other = magnifier_view(view[:, ::-1], defects)[0]
    assert not np.array_equal(other, clean.astype(np.float32))


def test_png16_is_read_back_by_pypng_as_the_rounded_values(tmp_path):
    import png

    from defectfix.errors import ImageError
    from defectfix.images import save_png16

    def decode(path):
        width, height, rows, info = png.Reader(filename=str(path)).asDirect()
        assert (width, height, info["bitdepth"], info["planes"]) == (29, 13, 16, 3)
        return np.vstack([np.asarray(r, dtype=np.int64) for r in rows]).reshape(height, width, 3)

    image = np.random.default_rng(3).uniform(-0.2, 1.2, size=(13, 29, 3)).astype(np.float32)
    image[0, :3] = [0.0, 1.0, 0.5]
    save_png16(tmp_path / "a.png", image)
    # oracle: pypng's own writer (the previous implementation) on the same 16-bit values
    levels = np.rint(np.clip(image, 0, 1) * 65535).astype(np.uint16)
    png.from_array(levels.reshape(13, 29 * 3), "RGB;16").save(str(tmp_path / "pypng.png"))
    assert np.array_equal(decode(tmp_path / "a.png"), decode(tmp_path / "pypng.png"))
    assert list(decode(tmp_path / "a.png")[0, 0]) == [0, 65535, 32768]
    with pytest.raises(ImageError, match="shape"):
        save_png16(tmp_path / "b.png", image[..., 0])


@pytest.mark.parametrize("figure", [True, False])
def test_write_correction_draws_the_figure_only_when_asked(small_case, tmp_path, figure):
    from defectfix.report import write_correction

    geometry, projection, defects = small_case
    result = correct_panel(smooth_view(), defects, geometry, projection=projection, spec=fixed_sart(2))
    paths = write_correction(result, tmp_path, figure=figure)
    names = {p.name for p in tmp_path.iterdir()}
    assert names == {"corrected.png", "corrected.npy", "metrics.json"} | ({"retina.png"} if figure else set())
    assert set(paths) == {"corrected_png", "corrected_npy", "metrics"} | ({"retina_png"} if figure else set())
    assert np.array_equal(np.load(tmp_path / "corrected.npy"), result.corrected_panel)


def _fresh_correction(view, defects, geometry, projection, spec, panel=None):
    """correct_panel with the per-view cache emptied first: what the cache must reproduce."""
    from defectfix import pipeline

    pipeline._VIEW_REFERENCES.clear()
    return correct_panel(view, defects, geometry, spec, projection=projection, panel=panel)


def _same_result(a, b):
    assert _without_times(a.metrics) == _without_times(b.metrics)
    assert np.array_equal(a.corrected_panel, b.corrected_panel)
    for key in ("ideal", "defect_free", "defective", "corrected"):
        assert np.array_equal(a.retina[key], b.retina[key]), key


def _without_times(metrics):
    solver = {k: v for k, v in metrics["solver"].items() if k not in ("seconds", "operator_setup_seconds")}
    return {**metrics, "solver": solver}


@pytest.mark.parametrize("target", ["panel", "ideal"])
def test_per_view_cache_serves_only_the_same_view_panel_and_projection(small_case, target):
    """What correct_panel keeps per view (ideal and defect-free retinal images, P m0, window
    statistics, the magnifier's clean view) is never served for other content: a view changed
    in place, another m0 for the same view, another P of the same geometry each get results
    equal to a correction with the cache emptied, and the same content in new arrays reuses it."""
    from defectfix import pipeline

    geometry, projection, defects = small_case
    other_defects = DefectMap.simulate(160, 90, density_multiplier=50, seed=8)
    view = smooth_view()
    spec = fixed_sart(4, target=target)
    first = _fresh_correction(view, defects, geometry, projection, spec)
    # same content in new arrays, other defects: served from the cache, the same as fresh
    cached = correct_panel(view.copy(), other_defects, geometry, projection=projection, spec=spec)
    assert len(pipeline._VIEW_REFERENCES[id(projection)][1]) == 1
    _same_result(cached, _fresh_correction(view.copy(), other_defects, geometry, projection, spec))
    _same_result(correct_panel(view, defects, geometry, projection=projection, spec=spec), first)
    # the caller's view changed in place: not the cached content any more
    view[10:20, 30:60] = 1.0 - view[10:20, 30:60]
    changed = correct_panel(view, defects, geometry, projection=projection, spec=spec)
    _same_result(changed, _fresh_correction(view, defects, geometry, projection, spec))
    assert changed.metrics["magnifier"] != first.metrics["magnifier"]
    # another m0 for the same view (the panel= of a caller): the reference follows m0
    panel = first.panel * np.float32(0.5)
    dimmed = correct_panel(smooth_view(), defects, geometry, projection=projection, panel=panel, spec=spec)
    _same_result(dimmed, _fresh_correction(smooth_view(), defects, geometry, projection, spec, panel=panel))
    assert not np.array_equal(dimmed.retina["defect_free"], first.retina["defect_free"])
    # another P object (equal or not) has its own entries
    other = build_projection(geometry, retina_shape=(50, 90))
    _same_result(correct_panel(smooth_view(), defects, geometry, projection=other, spec=spec),
                 _fresh_correction(smooth_view(), defects, geometry, other, spec))


def test_cached_retinal_images_are_read_only_and_outlive_no_projection(small_case):
    import gc

    from defectfix import pipeline

    geometry, _, defects = small_case
    projection = build_projection(geometry, retina_shape=(40, 70))
    result = correct_panel(smooth_view(), defects, geometry, projection=projection, spec=fixed_sart(2))
    for key in ("ideal", "defect_free"):  # shared by the view's corrections: nobody may change them
        with pytest.raises(ValueError, match="read-only"):
            result.retina[key][0, 0, 0] = 0.5
    key = id(projection)
    assert key in pipeline._VIEW_REFERENCES
    del projection, result
    gc.collect()
    assert key not in pipeline._VIEW_REFERENCES


def test_a_primed_magnifier_baseline_gives_the_same_metrics_bit_for_bit(small_case):
    """What a batch's parent hands its workers (magnifier_state) primes another process's cache
    (prime_magnifier): the same clean view and metrics as making them, and nothing is resized."""
    import defectfix.pipeline as pipeline

    geometry, projection, defects = small_case
    view = smooth_view()[::-1].copy()  # content no other test has cached
    state = {k: np.array(v) for k, v in pipeline.magnifier_state(view, 90, 160).items()}
    made = correct_panel(view, defects, geometry, projection=projection, spec=fixed_sart(2))
    pipeline._MAGNIFIER_REFERENCES.clear()  # as in a fresh worker
    pipeline._VIEW_REFERENCES.clear()
    pipeline.prime_magnifier(view, 90, 160, state)
    import skimage.transform

    original = skimage.transform.resize
    try:
        skimage.transform.resize = lambda *a, **k: pytest.fail("resized although primed")
        primed = correct_panel(view, defects, geometry, projection=projection, spec=fixed_sart(2))
    finally:
        skimage.transform.resize = original
    assert primed.metrics["magnifier"] == made.metrics["magnifier"]
    np.testing.assert_array_equal(magnifier_view(view, defects)[0], state["clean"])
    with pytest.raises(DefectfixError):
        pipeline.prime_magnifier(view, 45, 80, state)
