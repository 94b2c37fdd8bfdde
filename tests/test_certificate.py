"""The certified stop: its lower bounds never exceed the optimum (scipy's exact solver is the
oracle), and a certified run is as close to the optimum as it says."""

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings, strategies as st
from scipy.optimize import lsq_linear

import solvers
from solvers.certificate import DualBound, db_tolerance, dual_value


def _problem(seed, m=40, n=60, c=3, fixed=0.1, density=0.3, lower=0.0, upper=1.0):
    rng = np.random.default_rng(seed)
    P = sp.random_array((m, n), density=density, rng=rng, format="csr", dtype=np.float64)
    truth = rng.random((n, c))
    target = P @ truth + 0.05 * rng.standard_normal((m, c))
    mask = rng.random((n, c)) < fixed
    values = np.clip(rng.random((n, c)), lower, upper)
    return solvers.Problem(P, target, mask, values, lower=lower, upper=upper)


def _optimum(problem) -> float:
    """min objective, exactly: scipy's bounded least squares per channel on the free entries."""
    P = problem.operator.matrix.toarray() if sp.issparse(problem.operator.matrix) else np.asarray(problem.operator.matrix)
    lower = np.broadcast_to(problem.lower, problem.x_shape)
    upper = np.broadcast_to(problem.upper, problem.x_shape)
    total = 0.0
    for ch in range(problem.n_channels):
        free = problem.free_mask[:, ch]
        rhs = problem.target[:, ch] - P[:, ~free] @ problem.fixed_values[~free, ch]
        if not free.any():
            total += 0.5 * float(rhs @ rhs)
            continue
        fit = lsq_linear(P[:, free], rhs, bounds=(lower[free, ch], upper[free, ch]), method="bvls", tol=1e-14)
        res = P[:, free] @ fit.x - rhs
        total += 0.5 * float(res @ res)
    return total


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), scale=st.floats(1e-3, 10.0), fixed=st.floats(0.0, 0.5))
def test_any_dual_point_bounds_the_optimum_from_below(seed, scale, fixed):
    problem = _problem(seed, fixed=fixed)
    best = _optimum(problem)
    rng = np.random.default_rng(seed + 1)
    for y in (scale * rng.standard_normal(problem.target.shape), problem.residual(rng.random(problem.x_shape)),
              np.zeros(problem.target.shape)):
        assert dual_value(problem, y) <= best * (1 + 1e-9) + 1e-12


@pytest.mark.parametrize("bounds", [(0.0, 1.0), (-0.5, 2.0), (0.0, np.inf), (-np.inf, np.inf)])
def test_bounds_hold_for_other_boxes_and_are_tight_at_the_optimum(bounds):
    problem = _problem(3, lower=bounds[0], upper=bounds[1])
    best = _optimum(problem)
    ref = solvers.solve(problem, method="reference")
    lower = dual_value(problem, problem.residual(ref.x))
    assert lower <= best * (1 + 1e-9) + 1e-12
    if np.isfinite(bounds).all():  # the optimum's own residual proves the optimum
        assert lower >= best * (1 - 1e-6) - 1e-12
    # (towards an infinite bound a gradient entry of -1e-17 already makes the bound trivial)


def test_array_bounds_and_a_matrix_free_operator_give_the_same_bound():
    problem = _problem(5)
    rng = np.random.default_rng(0)
    y = rng.standard_normal(problem.target.shape)
    dense = problem.operator.matrix.toarray()

    class Dense:  # the operator protocol without a stored sparse matrix
        shape, dtype = dense.shape, np.dtype(np.float64)

        def matvec(self, x):
            return dense @ x

        def rmatvec(self, v):
            return dense.T @ v

    lo, hi = np.zeros(problem.x_shape), np.ones(problem.x_shape)
    other = solvers.Problem(Dense(), problem.target, problem.fixed_mask, problem.fixed_values, lower=lo, upper=hi)
    assert dual_value(other, y) == pytest.approx(dual_value(problem, y), rel=1e-12, abs=1e-15)


def test_frank_wolfe_gap_is_the_unscaled_bound_at_the_residual():
    """At y = P x - r, f(x) - D(y) is Problem.duality_gap(x); the best multiple is no worse."""
    problem = _problem(7)
    x = solvers.project(np.random.default_rng(1).random(problem.x_shape), problem)
    fw_lower = problem.objective(x) - problem.duality_gap(x)
    assert dual_value(problem, problem.residual(x)) >= fw_lower - 1e-12


@pytest.mark.parametrize("goal, dtype", [("rtol", np.float64), ("atol", np.float64), ("rtol", np.float32)])
def test_a_certified_run_is_within_what_it_proves(goal, dtype):
    problem = _problem(11, m=80, n=120)
    best = _optimum(problem)
    options = {"gap_rtol": db_tolerance(0.1)} if goal == "rtol" else {"gap_atol": 1e-3 * best}
    result = solvers.solve(problem, method="pg", max_iter=20_000, tol=0, dtype=dtype, **options)
    certificate = result.info["certificate"]
    assert result.stop_reason == "certified" and result.converged and certificate["certified"]
    true_gap = result.objective - best
    assert -1e-10 <= true_gap <= certificate["gap_bound"] + 1e-12
    assert certificate["gap_bound"] <= certificate["goal"]
    assert certificate["lower_bound"] <= best * (1 + 1e-9)
    if goal == "rtol":
        assert 10 * np.log10(result.objective / best) <= 0.1
    # a history entry records every test; the last one met the goal
    tests = [h for h in result.history if "gap_bound" in h]
    assert tests and tests[-1]["iteration"] == result.iterations


def test_sart_is_bounded_honestly_though_its_fixed_point_is_another_optimum():
    """SART converges to the row-weighted optimum, not eq. S.4's: its bound stays valid."""
    problem = _problem(11, m=80, n=120)
    best = _optimum(problem)
    result = solvers.solve(problem, method="sart", max_iter=300, tol=0, dtype=np.float64, gap_rtol=1e-6)
    certificate = result.info["certificate"]
    assert result.objective - best <= certificate["gap_bound"] + 1e-12
    assert certificate["lower_bound"] <= best * (1 + 1e-9)


def test_a_capped_run_reports_the_bound_it_reached():
    problem = _problem(13, m=80, n=120)
    result = solvers.solve(problem, method="pg", max_iter=3, tol=0, gap_rtol=1e-9)
    certificate = result.info["certificate"]
    assert result.stop_reason == "max_iter" and not certificate["certified"]
    assert certificate["gap_bound"] >= result.objective - _optimum(problem) - 1e-12
    assert certificate["gap_bound"] > certificate["goal"]


def test_a_stalled_bound_stops_the_run_with_its_own_reason():
    # SART's fixed point is the row-weighted optimum: its proven gap on eq. S.4 stops closing
    problem = _problem(11, m=80, n=120)
    result = solvers.solve(problem, method="sart", max_iter=20_000, tol=0, dtype=np.float64, gap_rtol=1e-12,
                           gap_stall=0.9)
    tests = [h["gap_bound"] for h in result.history if "gap_bound" in h]
    assert result.stop_reason == "bound_stalled" and not result.converged
    assert len(tests) >= 3 and tests[-1] > 0.9 * tests[-3] and result.iterations < 20_000
    assert not result.info["certificate"]["certified"]


def test_no_certificate_without_the_options():
    result = solvers.solve(_problem(2), method="pg", max_iter=5)
    assert "certificate" not in result.info and all("gap_bound" not in h for h in result.history)


@pytest.mark.parametrize("value", [-1.0, np.nan, "x", 1.0])
def test_bad_gap_options_are_refused(value):
    with pytest.raises(solvers.OptionError, match="gap_rtol"):
        solvers.solve(_problem(1), method="pg", gap_rtol=value)


def test_dual_bound_keeps_its_best_and_the_thorough_update_is_no_worse():
    problem = _problem(17, m=80, n=120)
    x = solvers.solve(problem, method="pg", max_iter=30, tol=0).x
    residual = problem.residual(x)
    adaptive, thorough = DualBound(problem), DualBound(problem)
    first = adaptive.update(residual)
    assert adaptive.update(np.zeros_like(residual)) == first  # a useless point never lowers it
    assert thorough.update(residual, thorough=True) >= first - 1e-15
    assert thorough.evaluations > adaptive.evaluations
    assert adaptive.gap(problem.objective(x)) == pytest.approx(problem.objective(x) - first)


def test_fused_pg_lends_its_residual_as_the_dual_point():
    """On the native fused step the dual point is the plan's buffer: the same values as a product."""
    if not solvers.native.available():
        pytest.skip("the native kernels are not built")
    problem = _problem(19, m=200, n=300, density=0.05)
    P32 = solvers.fast_operator(sp.csr_array(problem.operator.matrix, dtype=np.float32))
    p32 = solvers.Problem(P32, problem.target.astype(np.float32), problem.fixed_mask, problem.fixed_values)
    seen = []

    def record(info):
        state = info["state"]
        seen.append((np.array(state.dual_point()), np.asarray(p32.residual(info["x"]), np.float32)))

    solvers.solve(p32, method="pg", max_iter=4, tol=0, callback=record)
    for lent, computed in seen:
        np.testing.assert_allclose(lent, computed, rtol=1e-5, atol=1e-6)
