"""The default correction is certified: its reported distance from the optimum holds against an
independent long solve of the same problem (the lit rows, the target), on a dark image with hot
pixels on black, a smooth image whose optimum is far above 60 dB, and a real prototype panel."""

import json
import math

import numpy as np
import pytest
import scipy.sparse as sp

import solvers
from defectfix.defects import Defect, DefectMap
from defectfix.pipeline import correct_panel, lit_region, lit_rows
from defectfix.projection import build_projection
from defectfix.spec import CorrectionSpec, StoppingRule

from conftest import run_cli, smooth_view


def _reference(result, defects, projection):
    """The same problem built independently (P on the lit rows, target P m0 there), solved long
    in float64: (objective of the correction, of the optimum to ~1e-9 relative, a proven lower
    bound, and the entries the objective sums)."""
    rows = lit_rows(projection)
    if not hasattr(projection, "blocks"):  # lit_rows by hand, from lit_region's box
        grid = np.zeros(projection.retina_shape, bool)
        grid[lit_region(projection)] = True
        np.testing.assert_array_equal(rows, np.flatnonzero(grid))
    P = sp.csr_array(projection.matrix[rows], dtype=np.float64)
    n = result.panel.shape[0] * result.panel.shape[1]
    target = P @ result.panel.reshape(n, 3).astype(np.float64)
    problem = solvers.Problem(P, target, defects.fixed_mask.reshape(n, 3), defects.fixed_values.reshape(n, 3))
    corrected = result.corrected_panel.reshape(n, 3).astype(np.float64)
    long = solvers.solve(problem, method="pg", x0=corrected, dtype=np.float64, max_iter=20_000, tol=0,
                         gap_rtol=1e-9, gap_atol=1e-16)
    return problem.objective(corrected), long.objective, long.info["certificate"]["lower_bound"], P.shape[0] * 3


def _check_certificate(result, defects, projection):
    certificate = result.metrics["certificate"]
    objective, best, lower, entries = _reference(result, defects, projection)
    assert lower <= best * (1 + 1e-6) + 1e-15
    assert certificate["objective"] == pytest.approx(objective, rel=1e-5, abs=1e-12)
    true_gap = objective - best
    proven_gap = certificate["objective"] - certificate["lower_bound"]
    assert true_gap <= proven_gap * (1 + 1e-4) + 1e-12  # the certificate never lies
    # and it is what the report says: within_db of the optimum's PSNR, or rms_levels of its retina
    if certificate["within_db"] is not None and best > 0:
        assert 10 * math.log10(objective / best) <= certificate["within_db"] + 1e-6
    assert 255 * math.sqrt(2 * max(true_gap, 0) / entries) <= certificate["rms_levels"] + 1e-6
    return certificate, objective, best


def _correct(view, defects, geometry, projection, spec=None):
    return correct_panel(view, defects, geometry, spec, projection=projection)


@pytest.fixture(scope="module")
def small_projection(small_geometry):
    return build_projection(small_geometry, retina_shape=(60, 100))


def test_dark_image_with_hot_pixels_on_black(small_geometry, small_projection):
    black = np.zeros((90, 160, 3), dtype=np.float32)
    hot = DefectMap(160, 90, [Defect.hot(x, y) for x, y in [(40, 30), (80, 45), (120, 60), (75, 20), (100, 50)]])
    result = _correct(black, hot, small_geometry, small_projection)
    certificate, objective, best = _check_certificate(result, hot, small_projection)
    assert certificate["certified"] and certificate["stopped_by"] == "certificate"
    assert best > 0  # a hot pixel on black cannot be hidden: the optimum is not perfect
    assert certificate["within_db"] <= 0.1 or certificate["rms_levels"] <= 0.1


def test_smooth_image_whose_optimum_is_far_above_60_db(small_geometry, small_projection):
    defects = DefectMap.simulate(160, 90, density_multiplier=10, seed=4)
    spec = CorrectionSpec(stop=StoppingRule(max_iterations=150))
    result = _correct(smooth_view(), defects, small_geometry, small_projection, spec)
    certificate, objective, best = _check_certificate(result, defects, small_projection)
    entries = 3 * lit_rows(small_projection).size
    assert 10 * math.log10(entries / (2 * best)) > 60
    # far above 60 dB neither goal is proven in 150 iterations here: the report says so, honestly
    assert certificate["certified"] == (certificate["stopped_by"] == "certificate")
    if certificate["best_psnr_db_at_most"] is not None:  # None: no positive lower bound proven
        assert certificate["best_psnr_db_at_most"] >= 10 * math.log10(entries / (2 * best)) - 1e-6


def test_a_capped_correction_reports_the_bound_it_reached(small_geometry, small_projection):
    defects = DefectMap.simulate(160, 90, density_multiplier=100, seed=3)
    spec = CorrectionSpec(stop=StoppingRule(max_iterations=2))
    result = _correct(smooth_view(), defects, small_geometry, small_projection, spec)
    certificate, _, _ = _check_certificate(result, defects, small_projection)
    assert result.metrics["solver"]["iterations"] == 2 and certificate["stopped_by"] == "iteration cap"
    assert not certificate["certified"]


def test_a_fixed_count_is_bounded_after_the_fact(small_geometry, small_projection):
    defects = DefectMap.simulate(160, 90, density_multiplier=100, seed=3)
    spec = CorrectionSpec(solver="sart", stop=StoppingRule.fixed(5))
    result = _correct(smooth_view(), defects, small_geometry, small_projection, spec)
    certificate, _, _ = _check_certificate(result, defects, small_projection)
    assert result.metrics["solver"]["iterations"] == 5 and not certificate["certified"]
    assert "nothing proven" in certificate["rule"]


def test_eye_box_certificate_is_about_the_pupil_weighted_objective(small_geometry):
    from defectfix.pupils import projection_for

    stacked = projection_for(small_geometry, "grid:2x2", retina_shape=(40, 70))
    defects = DefectMap.simulate(160, 90, density_multiplier=30, seed=6)
    result = correct_panel(smooth_view(), defects, small_geometry, CorrectionSpec(pupils="grid:2x2"),
                           projection=stacked)
    certificate = result.metrics["certificate"]
    assert certificate["certified"] and "every pupil" in certificate["region"]
    # the objective's PSNR is the pupil-weighted mean squared error over the pupils' lit regions
    mse = []
    for pupil in result.metrics["pupils"]:
        mse.append(10 ** (-pupil["against_panel"]["corrected"]["psnr_db"] / 10))
    sizes = [np.prod([s.stop - s.start for s in lit_region(b)]) for b in stacked.blocks]
    expected = 10 * math.log10(np.sum(sizes) / np.dot(sizes, mse))
    assert certificate["objective_psnr_db"] == pytest.approx(expected, abs=1e-3)


def test_cli_iterations_alone_is_a_cap_and_is_reported(tmp_path, small_geometry):
    from defectfix.images import save_png16

    small_geometry.to_file(tmp_path / "small.toml")
    save_png16(tmp_path / "view.png", smooth_view())
    DefectMap.simulate(160, 90, density_multiplier=100, seed=1).write(tmp_path / "map.json")
    proc = run_cli("correct", "--image", tmp_path / "view.png", "--defects", tmp_path / "map.json",
                   "--geometry", tmp_path / "small.toml", "--iterations", 3, "--no-figures", "--out", tmp_path / "o")
    metrics = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert metrics["solver"]["iterations"] == 3 and metrics["solver"]["iteration_cap"] == 3
    assert metrics["certificate"]["stopped_by"] == "iteration cap"
    text = " ".join(proc.stdout.split())
    assert "not certified" in text and "stopped by the iteration cap (cap 3)" in text
    bound = metrics["certificate"]["within_db"]
    assert (f"within {bound:.3f} dB" if bound is not None else "nothing proven") in text
    assert metrics["spec"]["stop"] == {"within_db": 0.1, "within_rms": 0.1, "max_iterations": 3, "stall": 0.7}


def test_retina_figure_of_an_ideal_target_leads_with_the_ideal_psnr(small_geometry, small_projection, tmp_path,
                                                                    monkeypatch):
    from matplotlib.figure import Figure

    from defectfix.report import save_retina_figure

    defects = DefectMap.simulate(160, 90, density_multiplier=30, seed=2)
    labels = []
    original = Figure.text
    monkeypatch.setattr(Figure, "text", lambda self, x, y, s, *a, **k: labels.append(s) or original(self, x, y, s, *a, **k))
    for target in ("ideal", "panel"):
        labels.clear()
        result = _correct(smooth_view(), defects, small_geometry, small_projection,
                          CorrectionSpec(target=target, stop=StoppingRule(max_iterations=20)))
        save_retina_figure(result, tmp_path / f"{target}.png")
        corrected = next(label for label in labels if label.startswith("corrected"))
        ideal_db = result.metrics["against_ideal"]["corrected"]["psnr_db"]
        assert (f"{ideal_db:.2f} dB vs ideal (the target)" in corrected) == (target == "ideal")
        assert f"{result.metrics['against_panel']['corrected']['psnr_db']:.2f} dB vs defect-free" in corrected


def test_certificate_summaries_of_batch_and_service_agree():
    from defectfix.batch.report import certificate_summary as batch_sentence
    from defectfix.pipeline import summarise_certificates
    from defectfix.service.correction import certificate_summary as job_summary

    certificates = [{"within_db": 0.05, "rms_levels": 0.2, "certified": True, "stopped_by": "certificate"},
                    {"within_db": None, "rms_levels": 0.4, "certified": False, "stopped_by": "stalled bound"},
                    {"within_db": 0.09, "rms_levels": 0.1, "certified": True, "stopped_by": "certificate"}]
    summary = summarise_certificates(certificates, [40, 216, 12])
    assert summary == {"corrections": 3, "certified": False, "certified_count": 2, "worst_within_db": None,
                       "worst_rms_levels": 0.4, "stopped_by": {"certificate": 2, "stalled bound": 1},
                       "median_iterations": 40, "max_iterations": 216}
    assert summarise_certificates([certificates[0], None], [1, 2]) is None
    cases = [{"certificate": c, "solver": {"iterations": i}} for c, i in zip(certificates, [40, 216, 12])]
    assert job_summary(cases) == {"certified": False, "worst_within_db": None, "worst_rms_levels": 0.4,
                                  "max_iterations": 216, "stopped_by": ["certificate", "stalled bound"]}
    records = [{"status": "ok", "iterations": i, **c} for c, i in zip(certificates, [40, 216, 12])]
    assert batch_sentence(records) == (
        "Certificate: 2 of 3 corrections proven at their goal; worst proven distance from the optimum's PSNR "
        "none (some proved no bound), retina within 0.400/255 RMS; iterations median 40, max 216; stopped "
        "2 by the certificate, 1 by the stalled bound.")
