"""Optics: derived quantities from the thin-lens equations, validation, TOML round trip."""

import math

import numpy as np
import pytest

from defectfix.errors import GeometryError
from defectfix.optics import PUBLISHED_PERCEIVED_RESOLUTION, DisplayGeometry, pixel_centers_mm


def test_prototype_derived_quantities_match_thin_lens_formulas(prototype):
    f, d_l, d_e = 3.3, 3.28, 26.0
    s_v = f * d_l / (f - d_l)  # 1/d_l - 1/s_v = 1/f, virtual image
    assert prototype.virtual_image_offset_mm == pytest.approx(s_v)
    assert prototype.virtual_image_distance_mm == pytest.approx(d_e + s_v)
    assert prototype.magnification == pytest.approx(s_v / d_l)
    assert prototype.elemental_image_pitch_mm == pytest.approx(1.0 * (d_e + d_l) / d_e)
    assert prototype.eye_box_mm == pytest.approx(1.0 * d_e / d_l)
    assert prototype.pixel_pitch_mm == pytest.approx((0.012, 0.012))


def test_prototype_reproduces_published_figures(prototype):
    # Published: 29 degree field, perceived resolution 146 x 78.
    assert prototype.field_of_view_deg[0] == pytest.approx(29.0, abs=0.5)
    for got, published in zip(prototype.perceived_resolution, PUBLISHED_PERCEIVED_RESOLUTION):
        assert abs(got - published) / published < 0.10


def test_default_screen_fills_field_at_virtual_image(prototype):
    w, h = prototype.screen_size
    d_v = prototype.virtual_image_distance_mm
    assert prototype.screen_distance == pytest.approx(d_v)
    assert w == pytest.approx(15.36 * d_v / (26.0 + 3.28))
    assert h == pytest.approx(8.64 * d_v / (26.0 + 3.28))


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"microlens_gap_mm": 3.3}, "smaller than the focal"),
        ({"microlens_gap_mm": 4.0}, "smaller than the focal"),
        ({"display_width_mm": 0.0}, "display_width_mm must be a positive"),
        ({"eye_relief_mm": -1.0}, "eye_relief_mm must be a positive"),
        ({"display_width_px": 0}, "display_width_px must be a positive integer"),
        ({"pupil_diameter_mm": 9.0}, "larger than the eye box"),
        ({"display_orientation": "sideways"}, "display_orientation"),
        ({"microlens_offset_mm": (1.0,)}, "pair of numbers"),
        ({"screen_distance_mm": 10.0}, "must lie beyond the display"),
    ],
)
def test_invalid_geometry_is_rejected(prototype, changes, message):
    with pytest.raises(GeometryError, match=message):
        prototype.replace(**changes)


def test_toml_round_trip(tmp_path, prototype):
    geometry = prototype.replace(microlens_rotation_rad=0.1, microlens_offset_mm=(0.2, -0.1),
                                 display_orientation="inverted", screen_distance_mm=700.0)
    path = tmp_path / "g.toml"
    geometry.to_file(path)
    assert DisplayGeometry.from_file(path) == geometry


def test_bad_toml_files(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[geometry]\nmicrolens_pitch = 1.0\n")
    with pytest.raises(GeometryError, match="unknown geometry field"):
        DisplayGeometry.from_file(path)
    path.write_text("not = toml = at all")
    with pytest.raises(GeometryError, match="not valid TOML"):
        DisplayGeometry.from_file(path)
    with pytest.raises(GeometryError, match="cannot read"):
        DisplayGeometry.from_file(tmp_path / "missing.toml")


@pytest.mark.parametrize("rotation", [0.0, 0.3])
def test_lens_index_and_centre_are_inverse(prototype, rotation):
    geometry = prototype.replace(microlens_rotation_rad=rotation, microlens_offset_mm=(0.3, 0.1))
    k = np.stack(np.meshgrid(np.arange(-5, 6), np.arange(-4, 5)), axis=-1)
    centres = geometry.lens_center(k)
    assert np.array_equal(geometry.lens_index(centres, plane="lens"), k)
    # The pupil-centred elemental image of lens k is centred on the projection of its centre.
    scale = geometry.elemental_image_pitch_mm / geometry.microlens_pitch_mm
    assert np.array_equal(geometry.lens_index(centres * scale, plane="display"), k)
    # Spacing of lens centres is the pitch, along the rotated axes.
    step = geometry.lens_center(np.array([1, 0])) - geometry.lens_center(np.array([0, 0]))
    assert step == pytest.approx([math.cos(rotation), -math.sin(rotation)])


@pytest.mark.parametrize("orientation", ["upright", "inverted"])
def test_pixel_index_inverts_pixel_centres(small_geometry, orientation):
    geometry = small_geometry.replace(display_orientation=orientation)
    centres = pixel_centers_mm(geometry)
    row, col = geometry.pixel_index(centres)
    H, W = centres.shape[:2]
    assert np.array_equal(row, np.repeat(np.arange(H)[:, None], W, axis=1))
    assert np.array_equal(col, np.repeat(np.arange(W)[None, :], H, axis=0))
    assert geometry.pixel_index(np.array([[100.0, 0.0]]))[0][0] == -1


def test_inverted_panel_is_rotated_by_180_degrees(small_geometry):
    upright = pixel_centers_mm(small_geometry)
    inverted = pixel_centers_mm(small_geometry.replace(display_orientation="inverted"))
    assert np.allclose(inverted, upright[::-1, ::-1])
