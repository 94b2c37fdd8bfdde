"""Resampler (eq. S.1), prefilter (eq. S.2) and their agreement with the projection P."""

import math

import numpy as np
import pytest

from defectfix.errors import ImageError
from defectfix.optics import pixel_centers_mm
from defectfix.projection import ideal_retina
from defectfix.resample import antialias_length, antialias_view, resample_view
from skimage.metrics import peak_signal_noise_ratio

from conftest import smooth_view


def _ramp_view(height=90, width=160):
    """u-coordinate ramp in the red channel, v-coordinate ramp in green: values are the uv."""
    v, u = np.meshgrid((np.arange(height) + 0.5) / height, (np.arange(width) + 0.5) / width, indexing="ij")
    return np.stack([u, v, np.full_like(u, 0.25)], axis=-1).astype(np.float32)


@pytest.mark.parametrize("rotation", [0.0, 0.2])
def test_resampler_follows_equation_s1(small_geometry, rotation):
    """Oracle: a scalar transcription of eq. S.1 on a few pixels, looked up in a linear ramp."""
    geometry = small_geometry.replace(microlens_rotation_rad=rotation, screen_offset_mm=(5.0, -3.0))
    view = _ramp_view()
    panel = resample_view(view, geometry, antialias=False)
    pitch_ei = geometry.elemental_image_pitch_mm
    c, s = math.cos(rotation), math.sin(rotation)
    d_e, d_l, d_v = geometry.eye_relief_mm, geometry.microlens_gap_mm, geometry.screen_distance
    w_v, h_v = geometry.screen_size
    checked = 0
    for row, col in [(r, c) for r in range(3, 90, 11) for c in range(2, 160, 13)]:
        px = (col + 0.5 - 80) * geometry.pixel_pitch_mm[0]
        py = (45 - row - 0.5) * geometry.pixel_pitch_mm[1]
        # lens owning the pixel: nearest pupil-centred elemental image centre in the rotated grid
        kx = round((c * px - s * py) / pitch_ei)
        ky = round((s * px + c * py) / pitch_ei)
        lx, ly = c * kx + s * ky, -s * kx + c * ky  # R^T w_l k with w_l = 1 mm
        xv = lx + (d_v - d_e) / d_l * (px - lx) - 5.0
        yv = ly + (d_v - d_e) / d_l * (py - ly) + 3.0
        u, v = xv / w_v + 0.5, 0.5 - yv / h_v
        if 0.01 < u < 0.99 and 0.01 < v < 0.99:
            assert panel[row, col, 0] == pytest.approx(u, abs=1e-4)
            assert panel[row, col, 1] == pytest.approx(v, abs=1e-4)
            checked += 1
    assert checked >= 20


def test_inverted_orientation_rotates_the_panel(small_geometry):
    view = smooth_view()
    upright = resample_view(view, small_geometry)
    inverted = resample_view(view, small_geometry.replace(display_orientation="inverted"))
    assert np.allclose(inverted, upright[::-1, ::-1], atol=1e-6)


def test_exclude_border_blacks_out_partial_elemental_images(small_geometry):
    view = np.full((90, 160, 3), 0.7, dtype=np.float32)
    full = resample_view(view, small_geometry, antialias=False)
    excluded = resample_view(view, small_geometry.replace(exclude_border=True), antialias=False)
    index = small_geometry.lens_index(pixel_centers_mm(small_geometry), plane="display")
    inside = small_geometry.elemental_image_inside(index)
    assert 0 < inside.mean() < 1
    assert np.all(excluded[~inside] == 0)
    assert np.array_equal(excluded[inside], full[inside])
    # The prototype's 15.36 mm width holds 13 whole elemental images of 1.126 mm (13.6 fit).
    centres = np.unique(index[inside][:, 0])
    assert centres.size == math.floor(15.36 / small_geometry.elemental_image_pitch_mm)


def test_antialias_length_is_equation_s2(prototype):
    length_x, length_y = antialias_length(prototype)
    M = (prototype.screen_distance - prototype.eye_relief_mm) / prototype.microlens_gap_mm
    assert length_x == pytest.approx(M * 0.012 / prototype.screen_size[0])
    assert length_y == pytest.approx(M * 0.012 / prototype.screen_size[1])


def test_box_prefilter_keeps_constants_and_linear_ramps(prototype):
    ramp = _ramp_view(200, 300)
    filtered = antialias_view(ramp, prototype)
    # A symmetric box preserves linear functions away from the clamped border.
    assert np.allclose(filtered[10:-10, 10:-10], ramp[10:-10, 10:-10], atol=1e-5)
    constant = np.full((50, 60, 3), 0.3, dtype=np.float32)
    assert np.allclose(antialias_view(constant, prototype), 0.3, atol=1e-6)


def test_box_prefilter_spreads_an_impulse_over_the_filter_length(prototype):
    impulse = np.zeros((101, 1001, 3), dtype=np.float32)
    impulse[50, 500] = 1.0
    filtered = antialias_view(impulse, prototype)
    length_x, length_y = antialias_length(prototype)
    width_texels = length_x * 1001
    row = filtered[50, :, 0] / filtered[50, :, 0].sum()
    support = np.nonzero(row > 1e-7)[0]
    assert support.size == pytest.approx(width_texels + 1, abs=2)
    assert filtered[..., 0].sum() == pytest.approx(1.0, rel=1e-4)


def test_retina_of_resampled_view_matches_ideal_retina(prototype, prototype_projection):
    """For a smooth view, P @ resample_view(view) ~ ideal retinal image (central 60 % >= 35 dB)."""
    view = smooth_view()
    retina = prototype_projection.retina_image(resample_view(view, prototype))
    ideal = ideal_retina(view, prototype, prototype_projection.sampling)
    rows, cols = retina.shape[:2]
    central = (slice(int(0.2 * rows), int(0.8 * rows)), slice(int(0.2 * cols), int(0.8 * cols)))
    assert peak_signal_noise_ratio(ideal[central], retina[central], data_range=1.0) >= 35.0


def test_bad_view_images_are_rejected(prototype):
    with pytest.raises(ImageError, match=r"shape \(H, W, 3\)"):
        resample_view(np.zeros((4, 4, 2)), prototype)
    with pytest.raises(ImageError, match="NaN"):
        resample_view(np.full((4, 4, 3), np.nan), prototype)


@pytest.mark.parametrize("length, samples, axis", [(0.0067, 5, 1), (0.05, 27, 0), (0.2, 40, 1)])
def test_box_pass_equals_the_tap_loop_of_listing_s3(length, samples, axis):
    """Oracle: Listing S.3's loop transcribed directly (one bilinear lookup per tap)."""
    from defectfix.resample import _box_pass
    from defectfix.texture import sample_bilinear

    texture = np.random.default_rng(2).random((60, 90, 3), dtype=np.float32)
    H, W = texture.shape[:2]
    v, u = np.meshgrid((np.arange(H) + 0.5) / H, (np.arange(W) + 0.5) / W, indexing="ij")
    expected = np.zeros_like(texture)
    for i in range(samples):
        offset = length / (samples - 1) * i - length / 2
        uv = np.stack([u + offset, v] if axis == 1 else [u, v + offset], axis=-1)
        expected += sample_bilinear(texture, uv) / samples
    assert np.allclose(_box_pass(texture, length, samples, axis), expected, atol=1e-6)


def test_bilinear_lookup_matches_a_scalar_clamp_to_edge_transcription():
    """Oracle: GL_LINEAR with clamp-to-edge written out per sample, in float64."""
    from defectfix.texture import BilinearLookup, sample_bilinear

    rng = np.random.default_rng(5)
    texture = rng.uniform(size=(7, 11, 3)).astype(np.float32)
    uv = rng.uniform(-0.3, 1.3, size=(40, 2))
    got = BilinearLookup(uv, texture.shape[:2])(texture)
    assert np.array_equal(got, sample_bilinear(texture, uv))
    for (u, v), value in zip(uv, got):
        s, t = u * 11 - 0.5, v * 7 - 0.5
        x0, y0 = math.floor(s), math.floor(t)
        fs, ft = s - x0, t - y0

        def texel(x, y):
            return texture[min(max(y, 0), 6), min(max(x, 0), 10)].astype(np.float64)

        want = ((texel(x0, y0) * (1 - fs) + texel(x0 + 1, y0) * fs) * (1 - ft)
                + (texel(x0, y0 + 1) * (1 - fs) + texel(x0 + 1, y0 + 1) * fs) * ft)
        assert np.allclose(value, want, atol=1e-6)
    with pytest.raises(ImageError, match="lookup"):
        BilinearLookup(uv, (7, 11))(texture[:6])


def test_cached_panel_lookup_follows_the_geometry_and_view_size(small_geometry):
    """The per-geometry cache never hands one geometry's lookup to another."""
    view = smooth_view()
    shifted = small_geometry.replace(screen_offset_mm=(5.0, -3.0))
    first = resample_view(view, small_geometry, antialias=False)
    other = resample_view(view, shifted, antialias=False)
    assert not np.array_equal(first, other)
    assert np.array_equal(resample_view(view, small_geometry, antialias=False), first)
    smaller = resample_view(view[::2, ::2], small_geometry, antialias=False)
    assert smaller.shape == first.shape and not np.array_equal(smaller, first)
