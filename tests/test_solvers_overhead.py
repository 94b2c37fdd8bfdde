"""What a solve does once (restriction to the reached columns, final evaluation) is what it was.

The per-solve work was made cheaper: the restricted problem is built without re-validation and
kept per problem, the final evaluation of a float32 solve runs on the native kernels in float32
with float64 norms. Oracles: a Problem validated from the restricted arrays by hand, dense float64
NumPy transcriptions of the objective and the projected-gradient residual, and a fresh Problem's
solve.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

import solvers
from solvers import Problem, SparseOperator, native
from solvers.compaction import Subproblem


def _problem_arrays(seed=0, m=300, n=220, channels=3):
    """Nonnegative P with empty rows and columns, fixed pixels, per-pixel bounds."""
    rng = np.random.default_rng(seed)
    dense = rng.uniform(size=(m, n)) * (rng.uniform(size=(m, n)) < 0.05)
    dense[[0, 11, m - 1], :] = 0.0
    dense[:, [0, 3, 100, n - 1]] = 0.0
    target = dense @ rng.uniform(size=(n, channels))
    mask = rng.uniform(size=(n, channels)) < 0.1
    lower = np.where(rng.uniform(size=(n, channels)) < 0.2, 0.1, 0.0)
    upper = np.full((n, channels), 0.9)
    values = np.where(mask, rng.uniform(0.1, 0.9, size=(n, channels)), 0.0)
    return dense, target, mask, values, lower, upper


def _dense_objective_and_kkt(dense, target, mask, lower, upper, x):
    """Eq. S.4's half objective and projected-gradient residual, dense float64."""
    x = np.asarray(x, dtype=np.float64)
    residual = dense @ x - target
    gradient = dense.T @ residual
    step = np.clip(x - gradient, lower, upper) - x
    return 0.5 * float(np.sum(residual ** 2)), float(np.max(np.abs(step[~mask])))


def test_restrict_columns_equals_a_problem_validated_from_the_restricted_arrays():
    dense, target, mask, values, lower, upper = _problem_arrays()
    problem = Problem(sp.csr_array(dense), target, mask, values, lower, upper)
    columns = np.array([1, 2, 7, 50, 218])
    reduced = SparseOperator(sp.csr_array(dense[:, columns]))
    restricted = problem.restrict_columns(columns, reduced)
    oracle = Problem(reduced, target, mask[columns], values[columns], lower[columns],
                     upper[columns])
    assert restricted.operator is reduced
    assert restricted.x_shape == oracle.x_shape == (columns.size, 3)
    for name in ("target", "fixed_mask", "fixed_values", "lower", "upper", "free_mask"):
        got, want = getattr(restricted, name), getattr(oracle, name)
        np.testing.assert_array_equal(got, want, err_msg=name)
        assert not got.flags.writeable, name
    # scalar bounds pass through
    scalar = Problem(sp.csr_array(dense), target, mask, values).restrict_columns(columns, reduced)
    assert (scalar.lower, scalar.upper) == (0.0, 1.0)


def test_restrict_columns_refuses_an_operator_of_another_width():
    dense, target, mask, values, lower, upper = _problem_arrays()
    problem = Problem(sp.csr_array(dense), target, mask, values)
    with pytest.raises(solvers.ProblemError, match="does not fit 3 columns"):
        problem.restrict_columns(np.array([0, 1, 2]), SparseOperator(sp.csr_array(dense[:, :4])))


def test_cast_is_a_read_only_copy_made_once():
    dense, target, mask, values, _, _ = _problem_arrays()
    problem = Problem(sp.csr_array(dense), target, mask, values)
    cast = problem.cast("target", np.float32)
    assert cast.dtype == np.float32 and not cast.flags.writeable
    np.testing.assert_array_equal(cast, target.astype(np.float32))
    assert problem.cast("target", np.float32) is cast
    assert problem.cast("target", np.float64) is problem.target
    np.testing.assert_array_equal(problem.cast("fixed_values", np.float32),
                                  np.where(mask, values, 0.0).astype(np.float32))
    with pytest.raises(solvers.ProblemError, match="'target' or 'fixed_values'"):
        problem.cast("lower", np.float32)


def test_the_subproblem_of_a_problem_is_restricted_once_and_its_rest_norm_is_exact():
    dense, target, mask, values, lower, upper = _problem_arrays(seed=1)
    problem = Problem(sp.csr_array(dense), target, mask, values, lower, upper)
    rng = np.random.default_rng(5)
    x_full = rng.uniform(size=problem.x_shape).astype(np.float32)
    first = Subproblem.of(problem, x_full)
    second = Subproblem.of(problem, 2 * x_full)
    assert second.problem is first.problem  # one restriction per problem
    dropped = np.flatnonzero(~np.any(dense != 0, axis=0))
    kept = np.setdiff1d(np.arange(dense.shape[1]), dropped)
    np.testing.assert_array_equal(first.columns, kept)
    want = float(np.sum(x_full[dropped].astype(np.float64) ** 2))
    assert first.rest_sqnorm == pytest.approx(want, rel=1e-12)
    assert second.rest_sqnorm == pytest.approx(4 * want, rel=1e-12)


@pytest.mark.parametrize("method", ["sart", "pg"])
def test_repeated_solves_on_one_problem_equal_a_fresh_problems_solve(method):
    dense, target, mask, values, lower, upper = _problem_arrays(seed=2)
    P = sp.csr_array(dense)
    problem = Problem(P, target, mask, values, lower, upper)
    x0 = np.full(problem.x_shape, 0.5)
    first = solvers.solve(problem, method, x0=x0, max_iter=7, tol=0.0)
    again = solvers.solve(problem, method, x0=x0, max_iter=7, tol=0.0)
    fresh = solvers.solve(Problem(P, target, mask, values, lower, upper), method, x0=x0,
                          max_iter=7, tol=0.0)
    for result in (again, fresh):
        np.testing.assert_array_equal(result.x, first.x)
        assert result.objective == first.objective
        assert result.kkt_residual == first.kkt_residual


@pytest.mark.skipif(not native.available(), reason="native kernels not built")
@pytest.mark.parametrize("channels", [1, 3])
def test_float32_final_evaluation_on_native_agrees_with_float64(channels):
    dense, target, mask, values, lower, upper = _problem_arrays(seed=3, channels=channels)
    op = SparseOperator(sp.csr_array(dense), backend="native")
    problem = Problem(op, target, mask, values, lower, upper)
    rng = np.random.default_rng(9)
    for x in (rng.uniform(size=problem.x_shape),  # infeasible-ish: large KKT step
              solvers.solve(problem, "pg", max_iter=300, tol=0.0).x):  # near the optimum
        x32 = solvers.constraints.project(np.asarray(x, dtype=np.float32), problem)
        objective, kkt = problem.evaluate(x32)
        want_objective, want_kkt = _dense_objective_and_kkt(dense, target, mask, lower, upper,
                                                            x32)
        assert objective == pytest.approx(want_objective, rel=1e-6)
        assert abs(kkt - want_kkt) <= 1e-6 * max(1.0, want_kkt)
        # and the float64 evaluation is the dense transcription itself
        objective64, kkt64 = problem.evaluate(x32.astype(np.float64))
        assert objective64 == pytest.approx(want_objective, rel=1e-6)
        assert kkt64 == pytest.approx(want_kkt, rel=1e-6, abs=1e-6)


def test_evaluate_with_nothing_free_has_zero_kkt():
    dense, target, _, _, _, _ = _problem_arrays(channels=1)
    mask = np.ones((dense.shape[1], 1), bool)
    problem = Problem(sp.csr_array(dense), target, mask, np.full(mask.shape, 0.5))
    objective, kkt = problem.evaluate(np.full(problem.x_shape, 0.5, np.float32))
    assert kkt == 0.0
    assert objective == pytest.approx(0.5 * np.sum((dense @ np.full((dense.shape[1], 1), 0.5)
                                                    - target) ** 2), rel=1e-6)


def _fused_problem(seed=4):
    dense, target, mask, values, lower, upper = _problem_arrays(seed=seed)
    op = SparseOperator(sp.csr_array(dense), backend="native")
    return Problem(op, target, mask, values, lower, upper)


@pytest.mark.skipif(not native.available(), reason="native kernels not built")
@pytest.mark.parametrize("method", ["sart", "pg"])
def test_a_fused_solver_reuses_the_plan_of_a_problem_and_a_continued_result_is_exact(method):
    problem = _fused_problem()
    straight = solvers.solve(problem, method, max_iter=20, tol=0.0)
    first = solvers.solve(problem, method, max_iter=10, tol=0.0)
    assert first.state.plan is straight.state.plan  # the buffers are made once per problem
    other = solvers.solve(problem, method, x0=np.full(problem.x_shape, 0.3), max_iter=3, tol=0.0)
    assert other.state.plan is first.state.plan  # it moved the plan on...
    resumed = solvers.solve(problem, method, x0=first, max_iter=10, tol=0.0)
    np.testing.assert_array_equal(resumed.x, straight.x)  # ...and the continuation reloads
    assert resumed.objective == straight.objective
    # continuing it inside another run's callback (the same thread, which holds the plan):
    # both runs stay exact, the outer one reloading its iterate after the callback
    inner = []

    def callback(info):
        if not inner:
            inner.append(solvers.solve(problem, method, x0=first, max_iter=10, tol=0.0))

    outer = solvers.solve(problem, method, max_iter=3, tol=0.0, callback=callback)
    np.testing.assert_array_equal(inner[0].x, straight.x)
    np.testing.assert_array_equal(outer.x, solvers.solve(problem, method, max_iter=3, tol=0.0).x)


@pytest.mark.skipif(not native.available(), reason="native kernels not built")
def test_a_problem_keeps_one_plan_and_alternating_solvers_stay_exact():
    from solvers.base import _PLAN_CACHE

    problem = _fused_problem(seed=6)
    sart = solvers.solve(problem, "sart", max_iter=8, tol=0.0)
    pg = solvers.solve(problem, "pg", max_iter=8, tol=0.0)
    (restricted,) = [p for p in _PLAN_CACHE.keys() if p.target is problem.target]
    plans = _PLAN_CACHE[restricted]
    assert len(plans) == 1 and next(iter(plans.values()))[0] is pg.state.plan  # SART's dropped
    # each solver rebuilds its plan and gives what it gave before; a continuation stays exact
    np.testing.assert_array_equal(solvers.solve(problem, "sart", max_iter=8, tol=0.0).x, sart.x)
    assert len(plans) == 1
    resumed = solvers.solve(problem, "pg", x0=pg, max_iter=4, tol=0.0)
    np.testing.assert_array_equal(resumed.x, solvers.solve(problem, "pg", max_iter=12, tol=0.0).x)


@pytest.mark.skipif(not native.available(), reason="native kernels not built")
@pytest.mark.parametrize("method", ["sart", "pg"])
def test_a_solve_while_another_holds_the_plan_gets_its_own(method):
    problem = _fused_problem(seed=5)
    plain = solvers.solve(problem, method, max_iter=6, tol=0.0)
    inner = []

    def callback(info):  # a second solve of the same problem while the first steps its plan
        inner.append(solvers.solve(problem, method, max_iter=2, tol=0.0))

    outer = solvers.solve(problem, method, max_iter=6, tol=0.0, callback=callback)
    np.testing.assert_array_equal(outer.x, plain.x)
    assert all(r.state.plan is not outer.state.plan for r in inner)
    np.testing.assert_array_equal(inner[-1].x, solvers.solve(problem, method, max_iter=2,
                                                             tol=0.0).x)
    # by hand (init_state) a state keeps a plan of its own
    state = {"sart": solvers.SART, "pg": solvers.ProjectedGradient}[method]().init_state(problem)
    assert state.plan is not solvers.solve(problem, method, max_iter=1, tol=0.0).state.plan


def test_a_problem_made_with_copy_false_views_the_callers_target_and_mask_and_solves_the_same():
    dense, target, mask, values, lower, upper = _problem_arrays(seed=3)
    target32 = np.ascontiguousarray(target, dtype=np.float32)
    viewed = Problem(sp.csr_array(dense), target32, mask, values, lower, upper, copy=False)
    copied = Problem(sp.csr_array(dense), target32, mask, values, lower, upper)
    assert np.shares_memory(viewed.target, target32) and np.shares_memory(viewed.fixed_mask, mask)
    assert not np.shares_memory(copied.target, target32) and not np.shares_memory(copied.fixed_mask, mask)
    assert not viewed.target.flags.writeable and target32.flags.writeable  # the caller's stays writeable
    assert not viewed.fixed_mask.flags.writeable and mask.flags.writeable
    for method in ("sart", "pg"):
        np.testing.assert_array_equal(solvers.solve(viewed, method, max_iter=5, tol=0.0).x,
                                      solvers.solve(copied, method, max_iter=5, tol=0.0).x)
    # what is not already a stored dtype and layout is converted (a copy) all the same
    strided = Problem(sp.csr_array(dense), np.asfortranarray(target), mask.astype(np.uint8), values, copy=False)
    assert strided.target.dtype == np.float64 and not np.shares_memory(strided.target, target)
    assert strided.fixed_mask.dtype == bool
