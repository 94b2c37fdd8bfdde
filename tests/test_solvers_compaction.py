"""The row maps and norms of :mod:`solvers.compaction` against plain NumPy transcriptions.

What the run loop of every solver does around its iterations: the squared norm of the start
on the columns it does not iterate (``Subproblem.rest_sqnorm``), the restriction of the start to
the coupled columns and the expansion of an iterate back to the full panel. Each must give the
values (bit for bit) of the one-line NumPy expression it stands for, whatever the layout.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from numpy.testing import assert_array_equal

import solvers
from solvers.base import start_point
from solvers.compaction import (
    _SQNORM_BLOCK, ColumnCompaction, Subproblem, _coupled, _put_rows, sqnorm,
)


def _blockwise_sqnorm(flat: np.ndarray) -> float:
    """The float64 sum of squares of a 1-D array, summed by ``np.sum`` in blocks of
    ``_SQNORM_BLOCK`` elements."""
    return sum(float(np.sum(np.square(flat[b:b + _SQNORM_BLOCK], dtype=np.float64)))
               for b in range(0, flat.size, _SQNORM_BLOCK))


def _chunked_sqnorm(a: np.ndarray, rows: np.ndarray) -> float:
    """The oracle of ``sqnorm(a, rows)``: :func:`_blockwise_sqnorm` of ``a[rows]`` over chunks of
    as many whole rows as fit in ``_SQNORM_BLOCK`` elements (one row where none fits)."""
    width = max(1, int(np.prod(a.shape[1:])))
    step = max(1, _SQNORM_BLOCK // width)
    return sum(_blockwise_sqnorm(a[rows[begin:begin + step]].reshape(-1))
               for begin in range(0, len(rows), step))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("shape", [(50_000, 3), (70_001,), (20_000, 2, 2), (7, 3),
                                   (9, _SQNORM_BLOCK + 7)])
def test_sqnorm_of_rows_is_the_chunked_float64_sum_of_squares(dtype, shape):
    rng = np.random.default_rng(0)
    a = rng.normal(size=shape).astype(dtype)
    rows = np.sort(rng.choice(shape[0], size=shape[0] // 2 + 1, replace=False))
    assert sqnorm(a, rows) == _chunked_sqnorm(a, rows)
    scrambled = rng.permutation(rows)
    assert sqnorm(a, scrambled) == _chunked_sqnorm(a, scrambled)
    assert sqnorm(a, rows - shape[0]) == _chunked_sqnorm(a, rows)  # negative: from the end
    assert sqnorm(a, rows[:0]) == 0.0


@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.int32])
@pytest.mark.parametrize("size", [10, _SQNORM_BLOCK, 3 * _SQNORM_BLOCK + 5])
def test_sqnorm_of_an_array_is_the_blockwise_float64_sum_of_squares(dtype, size):
    a = (np.random.default_rng(1).normal(size=size) * 100).astype(dtype)
    expected = _blockwise_sqnorm(a)
    assert sqnorm(a) == expected
    assert sqnorm(a.reshape(-1, 1)[::-1]) == pytest.approx(expected, rel=1e-14)  # a copy


def test_sqnorm_rejects_rows_out_of_range():
    a = np.ones((5, 3))
    for bad in ([0, 5], [-6, 1]):
        with pytest.raises(IndexError, match="out of bounds"):
            sqnorm(a, np.array(bad))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_put_rows_is_fancy_assignment(dtype):
    rng = np.random.default_rng(2)
    rows = rng.choice(1000, size=300, replace=False)
    for shape in ((1000, 3), (1000,), (1000, 2, 2)):
        base = rng.normal(size=shape).astype(dtype)
        values = rng.normal(size=(300,) + shape[1:]).astype(dtype)
        layouts = {"contiguous": values, "strided": np.asfortranarray(values),
                   "other dtype": values.astype(np.float16), "broadcast": values[:1]}
        for name, v in layouts.items():
            expected, out = base.copy(), base.copy()
            expected[rows] = v
            _put_rows(out, rows, v)
            assert out.tobytes() == expected.tobytes(), name
        objects, expected = base.astype(object), base.astype(object)
        expected[rows] = values.astype(object)
        _put_rows(objects, rows, values.astype(object))
        assert_array_equal(objects, expected)
        strided_out, expected = np.asfortranarray(base), base.copy()
        expected[rows] = values
        _put_rows(strided_out, rows, values)
        assert_array_equal(strided_out, expected)


def test_put_rows_rejects_what_fancy_assignment_rejects():
    with pytest.raises(IndexError):
        _put_rows(np.zeros((4, 3)), np.array([1, 4]), np.ones((2, 3)))
    with pytest.raises(ValueError):
        _put_rows(np.zeros((4, 3)), np.array([1, 2]), np.ones((3, 3)))


def test_column_compaction_expand_keeps_the_fill_elsewhere():
    compaction = ColumnCompaction(np.array([1, 4]), 6)
    out = compaction.expand(np.array([[1.0, 2.0], [3.0, 4.0]]), fill=np.full((6, 2), -1.0))
    assert_array_equal(out, [[-1, -1], [1, 2], [-1, -1], [-1, -1], [3, 4], [-1, -1]])


def _compactable_problem(n=400, c=3):
    """A problem whose P reaches a scattered half of its columns, with fixed entries."""
    rng = np.random.default_rng(3)
    reached = np.sort(rng.choice(n, size=n // 2, replace=False))
    rows, cols = np.nonzero(rng.random((60, reached.size)) < 0.2)
    matrix = sp.csr_array((rng.random(rows.size) + 0.1, (rows, reached[cols])), shape=(60, n),
                          dtype=np.float32)
    mask = rng.random((n, c)) < 0.1
    values = np.where(mask, rng.random((n, c)), 0.0)
    problem = solvers.Problem(solvers.SparseOperator(matrix, backend="scipy"),
                              rng.random((60, c)), mask, values)
    return problem, rng


def test_subproblem_rest_sqnorm_restrict_and_expand_are_their_numpy_expressions():
    problem, rng = _compactable_problem()
    x0 = rng.normal(0.5, 0.6, size=problem.x_shape)
    start = start_point(problem, x0, np.float32)
    sub = Subproblem.of(problem, start)
    columns, _, dropped = _coupled(problem.operator)
    assert_array_equal(sub.columns, columns)
    assert sub.rest_sqnorm == pytest.approx(_chunked_sqnorm(start, dropped), rel=1e-12, abs=1e-12)

    restricted = sub.restrict(start)
    assert restricted.tobytes() == start[columns].tobytes()
    assert restricted.flags.c_contiguous and not np.shares_memory(restricted, start)

    x = rng.random((columns.size, problem.n_channels)).astype(np.float32)
    expected = start.copy()
    expected[columns] = x
    for layout in (x, np.asfortranarray(x)):
        full = sub.expand(layout)
        assert full.tobytes() == expected.tobytes()
        assert not np.shares_memory(full, sub.template)
    assert_array_equal(sub.template, start)  # the template is left as it was


def test_subproblem_rejects_a_start_of_another_size():
    problem, rng = _compactable_problem()
    with pytest.raises(solvers.OperatorError, match="rows"):
        Subproblem.of(problem, np.zeros((problem.x_shape[0] - 1, problem.n_channels)))
