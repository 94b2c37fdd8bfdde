"""GLSL shaders on a real OpenGL context (moderngl, headless EGL) against the NumPy reference.

Reference: :func:`defectfix.resample.resample_view` / :func:`antialias_view` (eq. S.1, S.2),
which tests/test_resample.py checks against a scalar transcription of eq. S.1.

Texel-boundary exception: the shaders compute in float32, the reference in float64. A pixel
whose centre lies within 1e-4 of an elemental-image boundary (in units of the elemental image
pitch), or whose ray lands within 1e-5 of the virtual screen's edge (texture units), may pick
the neighbouring lens or the other side of the edge; such pixels are left out of the 1/255
comparison, and the tests check that they are rare (and report how many differ).

If moderngl and libEGL are installed but no context can be made, these tests fail: CI machines
have Mesa (libegl1, libegl-mesa0, libgl1-mesa-dri). They skip only when the libraries are
absent, unless DEFECTFIX_REQUIRE_GL=1.
"""

import math
import os

import numpy as np
import pytest

from defectfix.errors import DefectfixError, ImageError
from defectfix.deploy.gl import (
    GLError,
    GLResampler,
    GLUnavailableError,
    _check_error,
    antialias_samples,
    create_context,
    egl_libraries_present,
    shader_source,
    shader_uniforms,
)
from defectfix.optics import pixel_centers_mm
from defectfix.resample import antialias_length, antialias_view, resample_view
from defectfix.texture import sample_bilinear, screen_to_uv

from conftest import smooth_view

TOLERANCE = 1.0 / 255.0


@pytest.fixture(scope="module")
def gl_context():
    """A headless OpenGL 3.3 context; fails (not skips) where the EGL libraries are installed."""
    try:
        ctx = create_context()
    except GLUnavailableError as exc:
        if egl_libraries_present() or os.environ.get("DEFECTFIX_REQUIRE_GL") == "1":
            pytest.fail(f"EGL libraries are installed but no headless context: {exc}")
        pytest.skip(f"no headless OpenGL here: {exc} (install Mesa EGL: apt-get install -y libegl1 libegl-mesa0 libgl1-mesa-dri)")
    yield ctx
    ctx.release()


def _smooth_view():
    return smooth_view(144, 256)


def _noise_view(height=90, width=160, seed=0):
    return np.random.default_rng(seed).random((height, width, 3)).astype(np.float32)


def _ambiguous_pixels(geometry, *, cell_eps=1e-4, edge_eps=1e-5):
    """Pixels where float32 may legitimately pick another lens or side of the screen edge."""
    x_s = pixel_centers_mm(geometry)
    pitch = geometry.elemental_image_pitch_mm
    magnify = pitch / geometry.microlens_pitch_mm
    c, s = math.cos(geometry.microlens_rotation_rad), math.sin(geometry.microlens_rotation_rad)
    rel = x_s - magnify * np.asarray(geometry.microlens_offset_mm)
    local = rel @ np.array([[c, -s], [s, c]]).T / pitch
    near_cell = np.any(np.abs(np.abs(local - np.floor(local)) - 0.5) < cell_eps, axis=-1)
    index = geometry.lens_index(x_s, plane="display")
    x_l = geometry.lens_center(index)
    scale = (geometry.screen_distance - geometry.eye_relief_mm) / geometry.microlens_gap_mm
    uv, _ = screen_to_uv(x_l + scale * (x_s - x_l), geometry.screen_size, geometry.screen_offset_mm)
    near_edge = np.any((np.abs(uv) < edge_eps) | (np.abs(uv - 1) < edge_eps), axis=-1)
    return near_cell | near_edge


def _assert_matches(panel, reference, geometry):
    assert panel.dtype == np.float32 and panel.shape == reference.shape
    ambiguous = _ambiguous_pixels(geometry)
    assert ambiguous.mean() < 0.01
    error = np.abs(panel - reference).max(axis=-1)
    bad = (error > TOLERANCE) & ~ambiguous
    assert not bad.any(), (f"{int(bad.sum())} pixels differ by more than 1/255 "
                           f"(max {error[~ambiguous].max():.3g})")


CASES = {
    "upright": {},
    "inverted": {"display_orientation": "inverted"},
    "rotated": {"microlens_rotation_rad": 0.3, "microlens_offset_mm": (0.2, -0.1)},
    "exclude_border": {"exclude_border": True},
    "exclude_border_rotated": {"exclude_border": True, "microlens_rotation_rad": -0.2},
    "screen": {"screen_distance_mm": 400.0, "screen_size_mm": (200.0, 120.0),
               "screen_offset_mm": (10.0, -5.0)},
}


@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("antialias", ["none", "separable"])
def test_glsl_resampler_equals_reference(gl_context, small_geometry, case, antialias):
    geometry = small_geometry.replace(**CASES[case])
    with GLResampler(geometry, antialias=antialias, context=gl_context) as gl:
        for view in (_smooth_view(), _noise_view()):
            reference = resample_view(view, geometry, antialias=antialias == "separable")
            _assert_matches(gl.resample(view), reference, geometry)


def test_exclude_border_and_orientation_change_the_gl_output(gl_context, small_geometry):
    """The flags reach the shader: exclusion blacks out pixels, inversion rotates by 180 deg."""
    view = _smooth_view()
    with GLResampler(small_geometry, antialias="none", context=gl_context) as gl:
        upright = gl.resample(view)
    geometry = small_geometry.replace(exclude_border=True)
    with GLResampler(geometry, antialias="none", context=gl_context) as gl:
        excluded = gl.resample(view)
    assert (excluded.max(axis=-1) == 0).sum() > (upright.max(axis=-1) == 0).sum()
    with GLResampler(small_geometry.replace(display_orientation="inverted"), antialias="none",
                     context=gl_context) as gl:
        inverted = gl.resample(view)
    assert np.allclose(inverted, upright[::-1, ::-1], atol=1e-5)


def test_glsl_resampler_on_the_prototype(gl_context, prototype):
    view = _noise_view(360, 640, seed=3)
    with GLResampler(prototype, antialias="separable", context=gl_context) as gl:
        _assert_matches(gl.resample(view), resample_view(view, prototype), prototype)


@pytest.mark.parametrize("samples", [None, 5])
def test_two_pass_prefilter_equals_antialias_view(gl_context, prototype, samples):
    view = _noise_view(150, 260, seed=1)
    with GLResampler(prototype, antialias_samples=samples, context=gl_context) as gl:
        filtered = gl.prefilter(view)
    reference = antialias_view(view, prototype, samples=samples)
    assert filtered.shape == reference.shape and filtered.dtype == np.float32
    assert np.abs(filtered - reference).max() <= TOLERANCE
    assert np.abs(filtered - reference).max() < 1e-5  # float32 all the way: far below 1/255


def test_tap_count_rule_matches_the_reference(prototype):
    length_x, _ = antialias_length(prototype)
    taps = antialias_samples(length_x, 1920)
    assert taps == max(2, math.ceil(length_x * 1920) + 1)
    assert antialias_samples(1e-9, 10) == 2


def _box2d_reference(view, geometry, samples):
    """Numpy transcription of resample_box2d.frag: mean of an Nx x Ny grid of bilinear taps of
    the raw view around the eq. S.1 point, black where the pixel sees no screen."""
    x_s = pixel_centers_mm(geometry)
    index = geometry.lens_index(x_s, plane="display")
    x_l = geometry.lens_center(index)
    scale = (geometry.screen_distance - geometry.eye_relief_mm) / geometry.microlens_gap_mm
    uv, inside = screen_to_uv(x_l + scale * (x_s - x_l), geometry.screen_size, geometry.screen_offset_mm)
    if geometry.exclude_border:
        inside &= geometry.elemental_image_inside(index)
    lengths = antialias_length(geometry)
    total = np.zeros(uv.shape[:2] + (3,), np.float64)
    for j in range(samples[1]):
        for i in range(samples[0]):
            offset = [lengths[a] * (k / (samples[a] - 1) - 0.5) for a, k in ((0, i), (1, j))]
            total += sample_bilinear(view, uv + np.array(offset))
    total /= samples[0] * samples[1]
    total[~inside] = 0
    return total.astype(np.float32)


@pytest.mark.parametrize("case", ["upright", "exclude_border_rotated", "inverted"])
def test_single_pass_box2d_variant(gl_context, small_geometry, case):
    """The single-pass variant equals its own transcription, and approximates the two-pass one."""
    geometry = small_geometry.replace(**CASES[case])
    view = _smooth_view()
    with GLResampler(geometry, antialias="single_pass", context=gl_context) as gl:
        single = gl.resample(view)
        taps = gl._taps()
    _assert_matches(single, _box2d_reference(view, geometry, taps), geometry)
    separable = resample_view(view, geometry)
    lit = separable.max(axis=-1) > 0
    assert np.abs(single - separable)[lit].mean() < 0.01


def test_float_framebuffer_is_read_as_float(gl_context, small_geometry):
    """A constant view of 0.3337 comes back as 0.3337, not as an 8-bit 85/255."""
    view = np.full((64, 96, 3), 0.3337, np.float32)
    with GLResampler(small_geometry, antialias="none", context=gl_context) as gl:
        panel = gl.resample(view)
    lit = panel[panel.max(axis=-1) > 0]
    assert lit.size and np.allclose(lit, 0.3337, atol=1e-6)


def test_uint8_views_use_the_texture_units_precision(gl_context, small_geometry):
    """Stated exception: an 8-bit view is filtered by the texture unit (8-bit weights on Mesa
    llvmpipe and most GPUs), within 2/255 of the reference on worst-case noise; the
    prefiltered path averages that out to within 1/255."""
    view = (_noise_view(seed=2) * 255).astype(np.uint8)
    for antialias, tolerance in (("none", 2 / 255), ("separable", TOLERANCE)):
        with GLResampler(small_geometry, antialias=antialias, context=gl_context) as gl:
            panel = gl.resample(view)
        reference = resample_view(view, small_geometry, antialias=antialias == "separable")
        keep = ~_ambiguous_pixels(small_geometry)
        assert np.abs(panel - reference)[keep].max() <= tolerance


def test_flip_y_draws_for_a_bottom_up_window(gl_context, small_geometry):
    uniforms = shader_uniforms(small_geometry)
    view = _smooth_view()
    with GLResampler(uniforms, antialias="none", context=gl_context) as gl:
        normal = gl.resample(view)
    uniforms["resample"]["flipY"]["value"] = True
    with GLResampler(uniforms, antialias="none", context=gl_context) as gl:
        flipped = gl.resample(view)
    assert np.array_equal(flipped, normal[::-1])


def test_every_shader_uniform_is_documented(gl_context, small_geometry):
    documented = shader_uniforms(small_geometry)
    for group in documented.values():
        for name, entry in group.items():
            assert set(entry) == {"type", "value", "unit", "description"}, name
    with GLResampler(small_geometry, context=gl_context) as gl:
        for role, program in gl._programs.items():
            members = {name for name in program if not name.startswith("gl_")}
            samplers = {"viewTexture", "sourceTexture"}
            known = set(documented["resample"]) | set(documented["antialias"]) | samplers
            known |= {"antialiasDirection"}  # set per pass by the runner
            assert members <= known, (role, members - known)
    program = gl_context.program(vertex_shader=shader_source("fullscreen.vert"),
                                 fragment_shader=shader_source("resample.frag"))
    resample_members = {name for name in program if not name.startswith("gl_")}
    program.release()
    assert resample_members == set(documented["resample"]) | {"viewTexture"}


def test_shader_sources_are_glsl_330_core_with_includes_spliced():
    for name in ("fullscreen.vert", "resample.frag", "antialias.frag", "resample_box2d.frag"):
        source = shader_source(name)
        assert source.splitlines()[0] == "#version 330 core"
        assert not any(line.lstrip().startswith("#include") for line in source.splitlines())
    assert "screenCoordinate" in shader_source("resample.frag")
    assert "screenCoordinate" in shader_source("resample_box2d.frag")
    with pytest.raises(FileNotFoundError):
        shader_source("missing.frag")


def test_gl_error_state_is_checked():
    class Stub:
        error = "GL_INVALID_OPERATION"

    with pytest.raises(GLError, match="GL_INVALID_OPERATION"):
        _check_error(Stub(), "a test")
    Stub.error = "GL_NO_ERROR"
    _check_error(Stub(), "a test")


def test_bad_arguments_raise(gl_context, small_geometry):
    with pytest.raises(DefectfixError, match="antialias must be one of"):
        GLResampler(small_geometry, antialias="box", context=gl_context)
    with pytest.raises(DefectfixError, match="antialias_samples"):
        GLResampler(small_geometry, antialias_samples=1, context=gl_context)
    with GLResampler(small_geometry, context=gl_context) as gl:
        with pytest.raises(ImageError, match=r"\(H, W, 3\)"):
            gl.resample(np.zeros((4, 4, 2), np.uint8))
        with pytest.raises(ImageError, match="out must be"):
            gl.resample(_smooth_view(), out=np.zeros((3, 3, 3), np.float32))
    assert not gl_context.error != "GL_NO_ERROR"
