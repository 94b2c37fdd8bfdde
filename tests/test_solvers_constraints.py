"""The projection of eq. S.4's constraints, the start point and the KKT residual against plain
NumPy transcriptions of what they compute.

The fast paths (fixed entries set by their flat index, clamping straight from ``x0`` into the
start, the KKT maximum without a mask pass) must give the bytes of the plain expressions.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from numpy.testing import assert_array_equal

import solvers
from solvers.base import start_point
from solvers.constraints import Constraints, fix_values, project


def _problem(n=60, c=3, *, bounds=(0.0, 1.0), fixed_fraction=0.2, seed=0):
    rng = np.random.default_rng(seed)
    mask = rng.random((n, c)) < fixed_fraction
    values = np.where(mask, 0.4 + 0.1 * rng.random((n, c)), 0.0)
    matrix = sp.random(25, n, density=0.3, random_state=seed, format="csr")
    return solvers.Problem(matrix, rng.random((25, c)), mask, values, *bounds), rng


def _plain_start(problem, x0, dtype) -> np.ndarray:
    """The oracle of ``start_point``: copy and cast, clip in ``dtype``, then fix by the mask."""
    n, c = problem.x_shape
    x = np.zeros((n, c), dtype) if x0 is None else np.array(x0, dtype=dtype).reshape(n, c)
    x = np.clip(x, problem.lower, problem.upper, out=x, casting="unsafe", dtype=dtype)
    np.copyto(x, problem.fixed_values, where=problem.fixed_mask, casting="unsafe")
    return x


def test_fixed_index_is_the_flat_index_of_the_mask_and_is_shared():
    problem, _ = _problem()
    index = problem.fixed_index
    assert_array_equal(index, np.flatnonzero(problem.fixed_mask))
    assert index.dtype == np.int64 and not index.flags.writeable
    assert problem.fixed_index is index  # found once
    assert problem.with_target(problem.target + 1.0).fixed_index is index
    restricted = problem.restrict_columns(np.arange(0, 60, 2), problem.operator.matrix[:, ::2])
    assert_array_equal(restricted.fixed_index, np.flatnonzero(problem.fixed_mask[::2]))
    assert_array_equal(Constraints.of(problem, np.float32).fixed_index, index)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_fix_values_by_index_equals_fix_values_by_mask(dtype):
    problem, rng = _problem()
    x = rng.normal(size=problem.x_shape).astype(dtype)
    by_mask = fix_values(x, problem.fixed_mask, problem.fixed_values)
    by_index = fix_values(x, problem.fixed_mask, problem.fixed_values,
                          fixed_index=problem.fixed_index)
    assert by_index.tobytes() == by_mask.tobytes()
    strided = np.asfortranarray(x)
    fix_values(strided, problem.fixed_mask, problem.fixed_values, out=strided,
               fixed_index=problem.fixed_index)
    assert_array_equal(strided, by_mask)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_project_into_another_array_is_cast_then_clip_then_fix(dtype):
    problem, rng = _problem(bounds=(np.linspace(0.0, 0.3, 60)[:, None], 0.9))
    x = rng.normal(0.5, 1.0, size=problem.x_shape)  # float64, outside the bounds
    out = np.empty(problem.x_shape, dtype)
    assert project(x, problem, out=out) is out
    assert out.tobytes() == _plain_start(problem, x, dtype).tobytes()
    for constraints in (problem, Constraints.of(problem, dtype)):
        inplace = x.astype(dtype)
        project(inplace, constraints, out=inplace)
        assert inplace.tobytes() == out.tobytes()


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("bounds", [(0.0, 1.0), (-np.inf, np.inf), "arrays"])
def test_start_point_is_cast_clip_fix(dtype, bounds):
    rng = np.random.default_rng(4)
    if bounds == "arrays":
        bounds = (rng.random((60, 1)) * 0.3, 0.8 + 0.2 * rng.random((60, 3)))
    problem, rng = _problem(bounds=bounds)
    starts = {
        "float64": rng.normal(0.5, 1.0, size=(60, 3)),
        "float32": rng.normal(0.5, 1.0, size=(60, 3)).astype(np.float32),
        "int": rng.integers(-2, 3, size=(60, 3)),
        "tiny negatives": np.full((60, 3), -1e-50),
        "strided": rng.normal(0.5, 1.0, size=(120, 3))[::2],
        "zeros": None,
    }
    for name, x0 in starts.items():
        got = start_point(problem, x0, dtype)
        assert got.dtype == dtype and got.flags.c_contiguous, name
        assert got.tobytes() == _plain_start(problem, x0, dtype).tobytes(), name
        if x0 is not None:
            assert not np.shares_memory(got, x0)


def test_start_point_leaves_x0_and_rejects_non_finite():
    problem, rng = _problem()
    x0 = rng.normal(size=problem.x_shape)
    before = x0.copy()
    start_point(problem, x0, np.float32)
    assert_array_equal(x0, before)
    x0[3, 1] = np.nan
    with pytest.raises(solvers.ProblemError, match="NaN or infinite"):
        start_point(problem, x0, np.float32)


def _plain_kkt(problem, x, g) -> float:
    """The oracle of the KKT residual from a gradient: the masked maximum, in ``x``'s dtype."""
    step = np.clip(np.subtract(x, g, dtype=x.dtype), problem.lower, problem.upper,
                   casting="unsafe", dtype=x.dtype)
    return float(np.max(np.abs(step - x), where=problem.free_mask, initial=0.0))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("fixed_fraction", [0.0, 0.3, 1.0])
def test_kkt_from_gradient_is_the_masked_maximum(dtype, fixed_fraction):
    problem, rng = _problem(fixed_fraction=fixed_fraction)
    x = start_point(problem, rng.random(problem.x_shape), dtype)
    g = 0.01 * rng.normal(size=problem.x_shape)
    g[problem.fixed_mask] = 100.0  # the largest steps are at fixed entries: they must not count
    g_padded = np.zeros((60, 4), dtype)
    g_padded[:, :3] = g
    for gradient in (g, g_padded[:, :3]):
        assert problem.kkt_from_gradient(x, gradient) == _plain_kkt(problem, x, gradient)
    free = np.flatnonzero(problem.free_mask)
    if free.size:
        g_nan = g.copy()
        g_nan.reshape(-1)[free[0]] = np.nan
        assert np.isnan(problem.kkt_from_gradient(x, g_nan))
    if fixed_fraction == 1.0:
        assert problem.kkt_from_gradient(x, g) == 0.0
