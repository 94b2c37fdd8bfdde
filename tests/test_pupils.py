"""Pupil specs (defectfix.pupils): every accepted form, str round trips, errors, and P per spec."""

import math

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st

from defectfix.errors import DefectfixError, ProjectionError
from defectfix.projection import EyeboxProjection, Projection, build_projection
from defectfix.pupils import PupilSpec, parse_pupils, projection_for

RETINA = (30, 50)  # a coarse retina keeps the traces fast


def grid_by_hand(geometry, n, diameter=None):
    """An n x n grid spanning every centre that keeps the whole pupil in the eye box, x fastest,
    rows from the top (+y) down: written out from the eye-box definition, not the library."""
    diameter = geometry.pupil_diameter_mm if diameter is None else diameter
    reach = (geometry.eye_box_mm - diameter) / 2
    axis = [0.0] if n == 1 else [-reach + 2 * reach * i / (n - 1) for i in range(n)]
    return np.array([(x, y) for y in reversed(axis) for x in axis])


@pytest.mark.parametrize("value, kind, count", [
    ("center", "center", 1),
    ("centre", "center", 1),
    ("  CENTER ", "center", 1),
    ("grid:3x3", "grid", 9),
    ("Grid: 5 x 5", "grid", 25),
    ("grid:1x1", "grid", 1),
    ("9", "grid", 9),
    (9, "grid", 9),
    (np.int64(4), "grid", 4),
    ("0,0; 1.5,-0.5", "points", 2),
    ("0.25,0.1", "points", 1),
    ([(0.5, 0)], "points", 1),
    ((0.5, 0.0), "points", 1),  # one (x, y) pair
    (np.array([[-1.0, 0.5], [0.0, 0.0], [1.2, -0.8]]), "points", 3),
    ([[1, 2], [3, 4]], "points", 2),
])
def test_every_accepted_form(value, kind, count):
    spec = parse_pupils(value)
    assert isinstance(spec, PupilSpec)
    assert spec.kind == kind
    assert len(spec) == spec.count() == count
    assert spec.is_single == (count == 1)
    assert parse_pupils(spec) is spec
    assert parse_pupils(str(spec)) == spec


def test_offsets_of_each_form(small_geometry):
    g = small_geometry
    assert parse_pupils("center").offsets_mm(g).tolist() == [[0.0, 0.0]]
    np.testing.assert_allclose(parse_pupils("grid:3x3").offsets_mm(g), grid_by_hand(g, 3), rtol=1e-6)
    np.testing.assert_allclose(parse_pupils(25).offsets_mm(g), grid_by_hand(g, 5), rtol=1e-6)
    np.testing.assert_allclose(parse_pupils(9).offsets_mm(g, pupil_diameter_mm=2.0),
                               grid_by_hand(g, 3, diameter=2.0), rtol=1e-6)
    assert parse_pupils("0,0; 1.5,-0.5").offsets_mm(g).tolist() == [[0, 0], [1.5, -0.5]]
    assert parse_pupils((0.5, -0.25)).offsets_mm(g).tolist() == [[0.5, -0.25]]


def test_text_forms():
    assert str(parse_pupils("centre")) == "center"
    assert str(parse_pupils(16)) == "grid:4x4"
    assert str(parse_pupils([(0.5, 0), (-1, 2.25)])) == "0.5,0.0;-1.0,2.25"


def test_equal_specs_compare_and_hash_equal():
    assert parse_pupils("0.5,0") == parse_pupils([(0.5, 0)]) == PupilSpec("points", points_mm=((0.5, 0),))
    assert hash(parse_pupils("grid:3x3")) == hash(parse_pupils(9))
    assert parse_pupils("grid:3x3") != parse_pupils("grid:5x5")


finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(finite, finite), min_size=1, max_size=30))
def test_property_points_round_trip_through_text_exactly(points):
    spec = parse_pupils(points)
    again = parse_pupils(str(spec))
    assert again == spec
    assert again.points_mm == tuple((float(x), float(y)) for x, y in points)


@given(st.integers(min_value=1, max_value=40))
def test_property_grids_round_trip(n):
    spec = parse_pupils(n * n)
    assert spec == PupilSpec.grid(n) and parse_pupils(str(spec)) == spec and len(spec) == n * n


@pytest.mark.parametrize("bad", [
    "", "   ", "grid:3x2", "grid:0x0", "grid:x", "grid:3", "1,2,3", "1;2", "a,b", "nan,0", "0,inf",
    "8", 8, 0, -4, True, None, [], [[1, 2, 3]], [(math.nan, 0)], [(0, math.inf)], np.zeros((2, 2, 2)),
    object(), {"x": 1},
])
def test_malformed_specs_are_projection_errors(bad):
    with pytest.raises(ProjectionError):
        parse_pupils(bad)


def test_errors_say_what_is_accepted_and_derive_from_defectfix_error():
    with pytest.raises(ProjectionError, match="grid:NxN") as caught:
        parse_pupils("left")
    assert isinstance(caught.value, DefectfixError)
    with pytest.raises(ProjectionError, match="square"):
        parse_pupils("grid:3x4")
    with pytest.raises(ProjectionError, match="shape"):
        parse_pupils([[1, 2, 3]])
    with pytest.raises(ProjectionError):
        PupilSpec("ring")
    with pytest.raises(ProjectionError):
        PupilSpec("grid", grid_size=0)


def test_projection_for_one_pupil_is_the_single_projection(small_geometry, tmp_path):
    for value, offset in (("center", (0.0, 0.0)), ("0.5,-0.25", (0.5, -0.25)), ([(0.5, -0.25)], (0.5, -0.25))):
        projection = projection_for(small_geometry, value, cache_dir=tmp_path, retina_shape=RETINA)
        assert isinstance(projection, Projection)
        assert projection.sampling.pupil_offset_mm == offset
        expected = build_projection(small_geometry, pupil_offset_mm=offset, retina_shape=RETINA, cache=False)
        assert projection.matrix.shape == (RETINA[0] * RETINA[1], 160 * 90)
        assert (projection.matrix != expected.matrix).nnz == 0


def test_projection_for_several_pupils_stacks_their_rows(small_geometry, tmp_path):
    offsets = [(-1.0, 0.5), (0.0, 0.0), (1.2, -0.8)]
    calls = []
    stacked = projection_for(small_geometry, offsets, cache_dir=tmp_path, retina_shape=RETINA, cache=False,
                             progress=lambda done, total: calls.append((done, total)))
    assert isinstance(stacked, EyeboxProjection)
    M = RETINA[0] * RETINA[1]
    assert stacked.matrix.shape == (3 * M, 160 * 90)
    expected = sp.vstack([build_projection(small_geometry, pupil_offset_mm=o, retina_shape=RETINA,
                                           cache=False).matrix for o in offsets]).tocsr()
    assert (stacked.matrix != expected).nnz == 0
    assert calls and calls[-1] == (3 * M, 3 * M)
    grid = projection_for(small_geometry, "grid:2x2", cache_dir=tmp_path, retina_shape=RETINA)
    np.testing.assert_allclose(grid.pupil_offsets_mm, grid_by_hand(small_geometry, 2), rtol=1e-6)


def test_projection_for_weights_always_stack_and_scale(small_geometry, tmp_path):
    one = projection_for(small_geometry, "center", weights=[4.0], cache_dir=tmp_path, retina_shape=RETINA)
    assert isinstance(one, EyeboxProjection) and one.n_pupils == 1
    plain = projection_for(small_geometry, "center", cache_dir=tmp_path, retina_shape=RETINA)
    np.testing.assert_allclose(one.matrix.toarray(), 2.0 * plain.matrix.toarray(), rtol=1e-6)


def test_projection_for_refuses_a_second_way_to_give_the_pupil(small_geometry):
    with pytest.raises(ProjectionError, match="pupils="):
        projection_for(small_geometry, "center", pupil_offset_mm=(0.5, 0))
    with pytest.raises(ProjectionError, match="leaves"):
        projection_for(small_geometry, "100,0", retina_shape=RETINA)
