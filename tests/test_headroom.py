"""Brightness headroom (defectfix.headroom): H = 0 is today's correction bit for bit; H > 0 is the
same problem on content dimmed into [0, 1 - H] (checked against a hand-built solve)."""

import math

import numpy as np
import pytest

import solvers
from defectfix.defects import Defect, DefectMap
from defectfix.errors import DefectfixError
from defectfix.headroom import MAX_HEADROOM, apply_headroom, validate_headroom
from defectfix.metrics import psnr
from defectfix.pipeline import correct_panel, lit_region, lit_rows
from spec_helpers import fixed_sart
from defectfix.projection import build_projection
from defectfix.resample import resample_view

from conftest import smooth_view


@pytest.fixture(scope="module")
def defects():
    return DefectMap.simulate(160, 90, density_multiplier=30, seed=5)


@pytest.fixture(scope="module")
def projection(small_geometry):
    return build_projection(small_geometry, retina_shape=(30, 50))


def _equal_nested(a, b):
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for key in a:
            _equal_nested(a[key], b[key])
    elif isinstance(a, float) and math.isnan(a):
        assert math.isnan(b)
    else:
        assert a == b or np.array_equal(a, b)


@pytest.mark.parametrize("target", ["panel", "ideal"])
def test_zero_headroom_is_bit_identical(small_geometry, defects, projection, target):
    view = smooth_view()
    today = correct_panel(view, defects, small_geometry, fixed_sart(8, target=target), projection=projection)
    zero = correct_panel(view, defects, small_geometry, fixed_sart(8, target=target, headroom=0.0),
                         projection=projection)
    for name in ("corrected_panel", "panel", "defective_panel"):
        got, want = getattr(zero, name), getattr(today, name)
        assert got.dtype == want.dtype and np.array_equal(got, want)
    for name in today.retina:
        assert np.array_equal(zero.retina[name], today.retina[name])
    assert zero.metrics["headroom"] == {"fraction": 0.0, "peak": 1.0}
    metrics_today, metrics_zero = dict(today.metrics), dict(zero.metrics)
    for m in (metrics_today, metrics_zero):
        m["solver"] = {k: v for k, v in m["solver"].items() if "seconds" not in k}  # wall clock
    _equal_nested(metrics_zero, metrics_today)


def test_headroom_solves_the_dimmed_problem(small_geometry, defects, projection):
    view, headroom, iterations = smooth_view(), 0.1, 6
    result = correct_panel(view, defects, small_geometry, fixed_sart(iterations, headroom=headroom),
                           projection=projection)
    m0 = resample_view(view, small_geometry) * np.float32(0.9)
    np.testing.assert_array_equal(result.panel, m0)
    assert result.panel.max() <= 0.9 + 1e-6
    # the same eq. S.4 built by hand on the lit rows: target P (0.9 m0), defects fixed, start at the
    # defective panel
    n = m0.shape[0] * m0.shape[1]
    x0 = np.where(defects.fixed_mask, defects.fixed_values, m0).reshape(n, 3)
    lit = projection.matrix[lit_rows(projection)]
    problem = solvers.Problem(lit, lit @ m0.reshape(n, 3),
                              defects.fixed_mask.reshape(n, 3), defects.fixed_values.reshape(n, 3))
    by_hand = solvers.solve(problem, method="sart", x0=x0, max_iter=iterations, tol=0).x
    np.testing.assert_allclose(result.corrected_panel.reshape(n, 3), by_hand, atol=2e-5)
    assert result.metrics["headroom"] == {"fraction": headroom, "peak": pytest.approx(0.9)}


def test_headroom_lets_bright_content_compensate_dark_defects(small_geometry, projection):
    # white content: the neighbours of a dead pixel are already at 1 and cannot rise without headroom
    white = np.ones((90, 160, 3), dtype=np.float32)
    dead = DefectMap(160, 90, [Defect.dead(x, y) for x, y in [(40, 30), (80, 45), (120, 60), (75, 20)]])
    box = lit_region(projection)

    def gain(h):
        r = correct_panel(white, dead, small_geometry, fixed_sart(30, headroom=h), projection=projection, panel=white)
        ref = projection.retina_image(r.panel)[box]
        return (psnr(ref, projection.retina_image(r.corrected_panel)[box])
                - psnr(ref, projection.retina_image(r.defective_panel)[box]))

    assert gain(0.0) < 0.05  # nothing to gain: the box 0 <= m <= 1 binds everywhere
    assert gain(0.1) > 3.0


@pytest.mark.parametrize("bad", [-0.01, MAX_HEADROOM + 0.01, 5, float("nan"), "ten", None])
def test_bad_headroom_is_a_clear_error(bad):
    with pytest.raises(DefectfixError, match="headroom must be"):
        validate_headroom(bad)


def test_apply_headroom():
    image = np.array([[0.0, 0.5, 1.0]], dtype=np.float32)
    assert apply_headroom(image, 0) is image
    np.testing.assert_array_equal(apply_headroom(image, 0.25), np.array([[0.0, 0.375, 0.75]], dtype=np.float32))


def _rows(gains_by_h, density="10x class IV"):
    return [{"density": density, "headroom_percent": h, "gain_db": g, "at_full_percent": 1.0,
             "at_zero_percent": 2.0} for h, g in gains_by_h.items()]


def test_bench_recommendation_follows_the_data():
    from defectfix.bench.headroom import _recommendation

    pays = _recommendation(_rows({0: 5.0, 2: 5.3, 5: 5.6, 10: 5.62}))[0]
    assert "H = 5 % adds +0.60 dB" in pays  # the smallest H within 0.05 dB of the best
    flat = _recommendation(_rows({0: 5.0, 2: 5.1, 5: 5.05, 10: 4.8}))[0]
    assert "keep H = 0" in flat and "beyond H = 2 % the gain falls" in flat
