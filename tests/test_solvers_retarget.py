"""A problem for a new P / target reusing the validated constraints (Problem.with_operator).

Oracle: the fully validated ``Problem(P', r', mask, values, lower, upper)`` built from the same
arrays: the stored arrays, the solvers' iterates (bit for bit) and the errors must agree.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

import solvers
from solvers import Problem, ProblemError, SparseOperator, native


def _constraints(seed=0, n=120, channels=3):
    rng = np.random.default_rng(seed)
    mask = rng.uniform(size=(n, channels)) < 0.1
    lower = np.where(rng.uniform(size=(n, channels)) < 0.2, 0.1, 0.0)
    upper = np.full((n, channels), 0.9)
    values = np.where(mask, rng.uniform(0.1, 0.9, size=(n, channels)), 0.0)
    return mask, values, lower, upper


def _matrix(seed, m, n=120):
    rng = np.random.default_rng(seed)
    dense = rng.uniform(size=(m, n)) * (rng.uniform(size=(m, n)) < 0.08)
    dense[:, [0, 7, n - 1]] = 0.0  # columns no row reaches (compaction drops them)
    return sp.csr_array(dense.astype(np.float32))


def _target(matrix, seed, channels=3):
    return matrix @ np.random.default_rng(seed).uniform(size=(matrix.shape[1], channels))


def _assert_same_problem(got: Problem, want: Problem):
    assert got.shape == want.shape and got.n_channels == want.n_channels
    for name in ("target", "fixed_mask", "fixed_values", "free_mask"):
        a, b = getattr(got, name), getattr(want, name)
        assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b), name
        assert not a.flags.writeable, name
    for a, b in zip(got.bounds, want.bounds):
        assert np.array_equal(np.asarray(a), np.asarray(b)) and np.shape(a) == np.shape(b)


@pytest.mark.parametrize("backend", ["scipy", "native"])
def test_new_operator_gives_the_validated_problem_and_the_same_iterates(backend):
    if backend == "native" and not native.available():
        pytest.skip("native kernels not built")
    mask, values, lower, upper = _constraints()
    first = Problem(SparseOperator(_matrix(1, 90), backend=backend), _target(_matrix(1, 90), 1),
                    mask, values, lower, upper)
    matrix = _matrix(2, 110)  # another pupil: another P, more rows
    target = _target(matrix, 2)
    got = first.with_operator(SparseOperator(matrix, backend=backend), target)
    want = Problem(SparseOperator(matrix, backend=backend), target, mask, values, lower, upper)
    _assert_same_problem(got, want)
    # the constraints are shared, not copied
    assert got.fixed_mask is first.fixed_mask and got.fixed_values is first.fixed_values
    assert got.lower is first.lower and got.upper is first.upper
    x0 = np.random.default_rng(3).uniform(size=want.x_shape).astype(np.float32)
    for method in ("sart", "pg"):
        a = solvers.solve(got, method=method, x0=x0, max_iter=15, tol=0, dtype=np.float32)
        b = solvers.solve(want, method=method, x0=x0, max_iter=15, tol=0, dtype=np.float32)
        assert np.array_equal(a.x, b.x), method
        assert a.objective == b.objective and a.kkt_residual == b.kkt_residual


def test_new_target_keeps_the_operator_and_matches_the_validated_problem():
    mask, values, lower, upper = _constraints(seed=4)
    matrix = _matrix(5, 80)
    first = Problem(matrix, _target(matrix, 5), mask, values, lower, upper)
    first.cast("fixed_values", np.float32)  # a cast copy made for the first solve
    target = _target(matrix, 6)
    got = first.with_target(target)
    want = Problem(matrix, target, mask, values, lower, upper)
    assert got.operator is first.operator
    _assert_same_problem(got, want)
    # the fixed values' cast copy carries over; the target's is the new target's
    assert got.cast("fixed_values", np.float32) is first.cast("fixed_values", np.float32)
    np.testing.assert_array_equal(got.cast("target", np.float32), target.astype(np.float32))
    a = solvers.solve(got, method="sart", max_iter=10, tol=0)
    b = solvers.solve(want, method="sart", max_iter=10, tol=0)
    assert np.array_equal(a.x, b.x)
    # the input target is copied: changing it later does not change the problem
    target[:] = 0.0
    assert np.array_equal(got.target, want.target)


def test_single_channel_and_per_pixel_bounds_carry_over():
    rng = np.random.default_rng(7)
    matrix = _matrix(8, 60, n=120)
    lower = np.where(rng.uniform(size=120) < 0.3, 0.2, 0.0)  # 1-D per-pixel bounds, C = 1
    first = Problem(matrix, _target(matrix, 8, channels=1)[:, 0], None, None, lower, 1.0)
    target = _target(matrix, 9, channels=1)[:, 0]
    got = first.with_operator(_matrix(9, 70, n=120), np.pad(target, (0, 10)))
    want = Problem(_matrix(9, 70, n=120), np.pad(target, (0, 10)), None, None, lower, 1.0)
    _assert_same_problem(got, want)
    assert got.lower.shape == (120, 1)


def test_only_the_new_parts_are_checked_and_errors_name_them():
    mask, values, lower, upper = _constraints(seed=10)
    matrix = _matrix(11, 50)
    first = Problem(matrix, _target(matrix, 11), mask, values, lower, upper)
    with pytest.raises(ProblemError, match="120 columns, got shape \\(50, 119\\)"):
        first.with_operator(sp.csr_array((50, 119), dtype=np.float32), np.zeros((50, 3)))
    with pytest.raises(ProblemError, match="3 channel\\(s\\), got shape \\(50, 2\\)"):
        first.with_target(np.zeros((50, 2)))
    with pytest.raises(ProblemError, match="target must have shape"):
        first.with_target(np.zeros((49, 3)))
    bad = _target(matrix, 12)
    bad[3, 1] = np.nan
    with pytest.raises(ProblemError, match="NaN or infinite"):
        first.with_target(bad)
    with pytest.raises(ProblemError, match="numeric"):
        first.with_target(np.full((50, 3), "a"))
    # the same errors as a full validation of those inputs
    with pytest.raises(ProblemError, match="NaN or infinite"):
        Problem(matrix, bad, mask, values, lower, upper)


@pytest.mark.skipif(not native.available(), reason="native kernels not built")
def test_sart_plan_with_a_new_target_iterates_as_a_fresh_plan():
    from solvers.sart import sart_weights

    matrix = _matrix(13, 90)
    mask, values, lower, upper = _constraints(seed=13)
    op = SparseOperator(matrix, backend="native")
    w, v = sart_weights(op, dtype=np.float32)
    kwargs = dict(row_weights=w, step=np.asarray(v, np.float32), lower=lower, upper=upper,
                  fixed_mask=mask, fixed_values=values)
    x0 = np.clip(np.random.default_rng(14).uniform(size=(120, 3)), lower, upper)
    x0 = np.where(mask, values, x0).astype(np.float32)
    first, second = (_target(matrix, s).astype(np.float32) for s in (15, 16))
    plan = op.native_operator().sart(first, **kwargs)
    plan.start(x0)
    plan.step()
    plan.set_target(second)
    with pytest.raises(solvers.OperatorError, match="start"):
        plan.step()  # the iterate's residual was for the old target
    fresh = op.native_operator().sart(second, **kwargs)
    assert plan.start(x0) == fresh.start(x0)
    for _ in range(5):
        assert plan.step() == fresh.step()
    assert np.array_equal(plan._x, fresh._x)
    with pytest.raises(solvers.OperatorError, match="shape \\(90, 3\\)"):
        plan.set_target(second[:, :2])


@pytest.mark.skipif(not native.available(), reason="native kernels not built")
def test_kernel_retarget_equals_a_kernel_set_up_for_the_new_target():
    from solvers.kernels import SARTKernel

    matrix = _matrix(17, 100)
    mask, values, lower, upper = _constraints(seed=17)
    first = Problem(SparseOperator(matrix, backend="native"), _target(matrix, 17), mask, values,
                    lower, upper)
    second = first.with_target(_target(matrix, 18))
    x0 = np.random.default_rng(19).uniform(size=first.x_shape).astype(np.float32)
    kernel = SARTKernel(first)
    x = kernel.start(x0)
    kernel.step(x)
    kernel.retarget(second)
    x = kernel.start(x0)
    fresh = SARTKernel(Problem(SparseOperator(matrix, backend="native"), second.target, mask,
                               values, lower, upper))
    y = fresh.start(x0)
    for _ in range(6):
        kernel.step(x)
        fresh.step(y)
    assert np.array_equal(kernel.solution(x), fresh.solution(y))
    with pytest.raises(solvers.OperatorError, match="retarget needs"):
        kernel.retarget(Problem(matrix, second.target, mask, values, lower, upper))
