"""Retinal defocus analysis (Appendix D): blur model and the shape of the PSNR table."""

import math

import numpy as np
import pytest

from defectfix.bench.defocus import run_defocus
from defectfix.defocus import (
    blur_disk_diameter_rad,
    comfort_zone_dioptres,
    disk_kernel,
    ideal_defocused_retina,
)
from defectfix.projection import build_projection, ideal_retina

from conftest import smooth_view


def test_blur_diameter_is_pupil_times_dioptric_error():
    # 4 mm pupil, object at 0.5 m (2 D), focused at 1 m (1 D): 0.004 m * 1 D = 4 mrad.
    assert blur_disk_diameter_rad(4.0, 500.0, 1000.0) == pytest.approx(0.004)
    assert blur_disk_diameter_rad(4.0, 700.0, 700.0) == 0.0


@pytest.mark.parametrize("radius", [0.3, 2.0, 5.5])
def test_disk_kernel_is_a_normalised_disk(radius):
    kernel = disk_kernel(radius)
    assert kernel.sum() == pytest.approx(1.0)
    assert np.allclose(kernel, kernel[::-1, ::-1]) and np.allclose(kernel, kernel.T)
    if radius >= 0.5:
        # unnormalised area (sum / max weight) approximates pi r^2
        area = 1.0 / kernel.max()
        assert area == pytest.approx(math.pi * radius ** 2, rel=0.08)


def test_in_focus_ideal_is_the_sharp_ideal(small_geometry):
    projection = build_projection(small_geometry, retina_shape=(30, 50), cache=False)
    view = smooth_view()
    sharp = ideal_retina(view, small_geometry.replace(screen_distance_mm=400.0), projection.sampling)
    same = ideal_defocused_retina(view, small_geometry, projection.sampling, object_mm=400.0,
                                  accommodation_mm=400.0)
    assert np.array_equal(sharp, same)
    blurred = ideal_defocused_retina(view, small_geometry, projection.sampling, object_mm=400.0,
                                     accommodation_mm=100.0)  # 30 mrad disk = 3 samples
    assert blurred.std() < sharp.std()  # blur lowers contrast


def test_comfort_zone_brackets_natural_viewing():
    focal = np.array([0.5, 1.5, 3.0])
    near, far = comfort_zone_dioptres(focal)
    assert np.all(far < focal) and np.all(focal < near)


def test_defocus_table_matches_the_seeds_reading(tmp_path):
    """Figure S.9: near natural viewing pixelization dominates; far from it PSNR rises."""
    result = run_defocus(tmp_path, dioptres=(0.5, 3.5), images=("astronaut",), retina_oversample=1.5)
    table = result["table"]
    assert table[0, 1] > table[0, 0] + 3 and table[1, 0] > table[1, 1] + 3
    for name in ("defocus.csv", "defocus.md", "defocus.png"):
        assert (tmp_path / name).stat().st_size > 100
    assert "PSNR rises outside the zone" in (tmp_path / "defocus.md").read_text()
