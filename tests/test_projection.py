"""Projection matrix P: invariants, an independent per-ray oracle, caching and validation."""

import os
import time

import numpy as np
import pytest
import scipy.sparse as sp

from defectfix.errors import ProjectionError
from defectfix.projection import build_projection, pupil_samples_unit_disk


def test_matrix_type_shape_and_row_sums(small_geometry):
    projection = build_projection(small_geometry, retina_shape=(40, 70), cache=False)
    P = projection.matrix
    assert isinstance(P, sp.csr_array) and P.dtype == np.float32
    assert P.shape == (40 * 70, 160 * 90)
    row_sums = P.sum(axis=1)
    assert row_sums.min() >= 0 and row_sums.max() <= 1 + 1e-6
    assert np.all(P.data > 0)


def test_centred_pupil_in_focus_sees_full_row_sums_in_central_field(prototype_projection):
    P = prototype_projection.matrix
    rows, cols = prototype_projection.retina_shape
    row_sums = P.sum(axis=1).reshape(rows, cols)
    central = row_sums[int(0.2 * rows):int(0.8 * rows), int(0.2 * cols):int(0.8 * cols)]
    assert central.min() > 0.999


def test_prototype_is_mirror_symmetric(prototype_projection):
    """Mirroring the panel left-right mirrors the retinal image (symmetric optics and pupil)."""
    P = prototype_projection.matrix
    rows, cols = prototype_projection.retina_shape
    rng = np.random.default_rng(1)
    panel = rng.random((720, 1280, 3), dtype=np.float32)
    direct = prototype_projection.retina_image(panel)
    mirrored = prototype_projection.retina_image(panel[:, ::-1])[:, ::-1]
    # Rays that land exactly on a pixel boundary may fall on either side; allow a tiny share.
    differs = np.abs(direct - mirrored) > 1e-4
    assert differs.mean() < 0.002
    assert np.abs(direct - mirrored).mean() < 1e-4


def _oracle_row(geometry, q, pupil_points):
    """Per-ray trace with the thin-lens *imaging* equation (independent of the slope form).

    A ray through lens centre c that reaches the eye's focus point q came from the display
    point whose virtual image is q: c + M (x_d - c) = q when q lies on the virtual image plane.
    """
    d_e = geometry.eye_relief_mm
    d_a = geometry.virtual_image_distance_mm
    M = geometry.magnification
    w = geometry.display_width_px
    p = geometry.pixel_pitch_mm[0]
    weights = {}
    for u in pupil_points:
        x_lens = u + (q - u) * d_e / d_a
        k = np.rint(x_lens / geometry.microlens_pitch_mm)
        c = k * geometry.microlens_pitch_mm
        x_d = c + (q - c) / M
        col = int(np.floor(x_d[0] / p + geometry.display_width_px / 2))
        row = int(np.floor(geometry.display_height_px / 2 - x_d[1] / p))
        if 0 <= col < w and 0 <= row < geometry.display_height_px:
            weights[row * w + col] = weights.get(row * w + col, 0.0) + 1.0 / len(pupil_points)
    return weights


def test_in_focus_rows_match_thin_lens_imaging_oracle(small_geometry):
    projection = build_projection(small_geometry, retina_shape=(9, 15), pupil_samples=16, cache=False)
    assert projection.sampling.focus_distance_mm == pytest.approx(small_geometry.virtual_image_distance_mm)
    pupil = 0.5 * small_geometry.pupil_diameter_mm * pupil_samples_unit_disk(16)
    P = projection.matrix
    q_all = projection.sampling.focus_points_mm()
    for m in range(P.shape[0]):
        expected = _oracle_row(small_geometry, q_all[m], pupil)
        start, stop = P.indptr[m], P.indptr[m + 1]
        got = dict(zip(P.indices[start:stop].tolist(), P.data[start:stop].tolist()))
        assert got.keys() == expected.keys(), m
        for key in got:
            assert got[key] == pytest.approx(expected[key], abs=1e-6)


def test_defocus_spreads_rays_over_more_pixels(prototype):
    focused = build_projection(prototype, retina_shape=(20, 30), cache=False)
    defocused = build_projection(prototype, retina_shape=(20, 30), accommodation_mm=250.0, cache=False)
    assert defocused.matrix.nnz > 1.5 * focused.matrix.nnz
    assert defocused.sampling.focus_distance_mm == 250.0


def test_off_centre_pupil_changes_the_matrix(small_geometry):
    centred = build_projection(small_geometry, retina_shape=(20, 30), cache=False)
    moved = build_projection(small_geometry, retina_shape=(20, 30), pupil_offset_mm=(1.5, 0.0), cache=False)
    assert (centred.matrix != moved.matrix).nnz > 0


def test_cache_round_trip_is_fast_and_exact(tmp_path, small_geometry):
    first = build_projection(small_geometry, retina_shape=(60, 100), cache_dir=tmp_path)
    assert not first.from_cache
    start = time.perf_counter()
    second = build_projection(small_geometry, retina_shape=(60, 100), cache_dir=tmp_path)
    assert time.perf_counter() - start < 1.0
    assert second.from_cache
    assert (first.matrix != second.matrix).nnz == 0
    other = build_projection(small_geometry, retina_shape=(60, 100), pupil_diameter_mm=3.0, cache_dir=tmp_path)
    assert not other.from_cache
    assert len(list(tmp_path.glob("P-*.npz"))) == 2


def test_damaged_cache_file_is_rebuilt(tmp_path, small_geometry):
    build_projection(small_geometry, retina_shape=(10, 10), cache_dir=tmp_path)
    (path,) = tmp_path.glob("P-*.npz")
    path.write_bytes(b"garbage")
    again = build_projection(small_geometry, retina_shape=(10, 10), cache_dir=tmp_path)
    assert not again.from_cache and again.matrix.shape == (100, 160 * 90)


def test_pupil_samples_are_stratified_over_the_disk():
    points = pupil_samples_unit_disk(64)
    radius2 = (points ** 2).sum(axis=1)
    assert radius2.max() <= 1 + 1e-12
    assert radius2.mean() == pytest.approx(0.5, abs=0.02)  # uniform over area: E[r^2] = 1/2
    mirrored = {tuple(np.round(p * [-1, 1], 9)) for p in points}
    assert mirrored == {tuple(np.round(p, 9)) for p in points}


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"pupil_offset_mm": (3.0, 0.0)}, "leaves the"),
        ({"pupil_samples": 10}, "square number"),
        ({"retina_shape": (0, 10)}, "retina_shape must be positive"),
        ({"pupil_diameter_mm": -1.0}, "pupil_diameter_mm must be positive"),
        ({"accommodation_mm": -5.0}, "accommodation_mm"),
        ({"pupil_offset_mm": 1.0}, "pupil_offset_mm must be a pair"),
    ],
)
def test_invalid_requests_are_rejected(small_geometry, kwargs, message):
    with pytest.raises(ProjectionError, match=message):
        build_projection(small_geometry, cache=False, **kwargs)


def test_release_freed_memory_returns_heap_holes_to_the_os():
    from defectfix.projection import release_freed_memory

    def rss():
        with open("/proc/self/status") as f:
            return next(int(line.split()[1]) * 1024 for line in f if line.startswith("VmRSS"))

    if not os.path.exists("/proc/self/status") or not release_freed_memory():
        pytest.skip("needs Linux with glibc's malloc_trim")
    # 100 KB pieces come from the heap (under glibc's mmap threshold); freeing every other one
    # leaves holes the heap cannot give back by itself
    pieces = [np.ones(100_000 // 8) for _ in range(2000)]
    del pieces[::2]
    before = rss()
    assert release_freed_memory()
    assert before - rss() > 50 * 2**20
    assert all(p[0] == 1.0 for p in pieces)  # what is still held is untouched
