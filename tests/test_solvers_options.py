"""What is true of every registered solver: the shared options, warm starts and stop rules.

Every solver runs through ``solvers.base.IterativeSolver``'s loop, so ``kkt_tol``, ``tol``,
``max_iter`` and a warm start from a previous ``SolverResult`` mean the same for all of them
(docs/solvers.md, "One shape for every solver").

Oracles, independent of the package's code:

- `_dense_kkt`: the projected-gradient residual ``max |clip(x - P^T (P x - r), lo, hi) - x|``
  over the free entries, written out on a dense copy of P;
- `_change`: the relative change ``||x_k - x_{k-1}|| / ||x_{k-1}||`` of the full iterates the
  callback sees, in float64;
- one long run of 2k iterations, against which k + k iterations (a warm start from the first
  result) are compared.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from numpy.testing import assert_allclose, assert_array_equal

import solvers
from solvers.errors import OptionError

JAXOPT = solvers.JAXOPT_AVAILABLE
NAMES = ["sart", "pg", "lbfgsb", "reference"] + (["jaxopt-pg", "jaxopt-lbfgsb"] if JAXOPT else [])
#: Solvers whose state holds all they need: resuming a result continues the run exactly.
EXACT_RESUME = ["sart", "pg", "reference"] + (["jaxopt-pg"] if JAXOPT else [])

#: Per solver, options that make it iterate (the reference's direct path is one step).
ITERATE = {
    "sart": dict(dtype=np.float64),
    "pg": dict(dtype=np.float64),
    "reference": dict(strategy="accelerated", kkt_every=1),
}


def _options(name, **overrides):
    return {**ITERATE.get(name, {}), **overrides}


def _make(seed=0, m=40, n=30, c=3, density=0.3, fixed_fraction=0.15):
    """Inconsistent targets, active bounds, fixed entries, and two columns no row reaches.

    Rows that are not empty sum to 1, as the rows of a projection matrix do: then SART's row
    weights are all 1 and its fixed point is eq. S.4's optimum too (docs/solvers.md), so
    ``kkt_tol`` can stop it.
    """
    rng = np.random.default_rng(seed)
    dense = rng.uniform(0.0, 1.0, (m, n)) * (rng.uniform(size=(m, n)) < density)
    dense[[0, 5], :] = 0.0
    dense[:, [3, 7]] = 0.0
    sums = dense.sum(axis=1, keepdims=True)
    dense = np.where(sums > 0, dense / np.where(sums > 0, sums, 1.0), 0.0)
    mask = rng.uniform(size=(n, c)) < fixed_fraction
    values = np.where(mask, rng.choice([0.0, 1.0, 0.3], size=(n, c)), 0.0)
    target = dense @ rng.uniform(-0.5, 1.5, (n, c)) + 0.3 * rng.standard_normal((m, c))
    return dense, solvers.Problem(sp.csr_array(dense), target, mask, values)


def _dense_kkt(dense, problem, x):
    x = np.asarray(x, np.float64)
    g = dense.T @ (dense @ x - problem.target)
    step = np.clip(x - g, 0.0, 1.0) - x
    free = ~problem.fixed_mask
    return float(np.max(np.abs(step[free]))) if free.any() else 0.0


def _change(new, old):
    return float(np.linalg.norm(new - old) / max(np.linalg.norm(old), np.finfo(np.float64).tiny))


def _assert_feasible(problem, x):
    x = np.asarray(x)
    assert np.all(np.isfinite(x)) and np.all((x >= 0) & (x <= 1))
    want = problem.fixed_values.astype(x.dtype)
    assert_array_equal(x[problem.fixed_mask], want[problem.fixed_mask])


# ---------------------------------------------------------------------------------------------
# kkt_tol


@pytest.mark.parametrize("name", NAMES)
def test_kkt_tol_stops_every_solver_at_the_first_iterate_below_it(name):
    dense, problem = _make(1)
    kkt_tol = 1e-3
    seen = []
    result = solvers.solve(problem, method=name, max_iter=5000, tol=0.0, kkt_tol=kkt_tol,
                           callback=lambda info: seen.append(np.array(info["x"], np.float64)),
                           **_options(name))
    assert result.stop_reason == "tol" and result.converged
    kkts = [_dense_kkt(dense, problem, x) for x in seen]
    assert len(kkts) == result.iterations == len(result.history) > 1
    assert kkts[-1] < kkt_tol and all(k >= kkt_tol * (1 - 1e-9) for k in kkts[:-1])
    recorded = [h["kkt_residual"] for h in result.history]
    assert_allclose(recorded, kkts, rtol=1e-6, atol=1e-12)
    assert_allclose(result.kkt_residual, kkts[-1], rtol=1e-6, atol=1e-12)
    _assert_feasible(problem, result.x)


def test_sart_accepts_kkt_tol_through_solve():
    dense, problem = _make(2)
    result = solvers.solve(problem, "sart", kkt_tol=1e-3, max_iter=10000, tol=0.0)
    assert result.stop_reason == "tol" and result.kkt_residual < 1e-3
    assert _dense_kkt(dense, problem, result.x) < 1e-3
    with pytest.raises(OptionError, match="kkt_tol must be finite"):
        solvers.SART(kkt_tol=-1.0)


# ---------------------------------------------------------------------------------------------
# Warm start from a previous result


@pytest.mark.parametrize("name", EXACT_RESUME)
def test_warm_start_from_a_result_continues_exactly(name):
    _, problem = _make(3)
    options = _options(name, tol=0.0, kkt_tol=0.0)
    first = solvers.solve(problem, method=name, max_iter=10, **options)
    second = solvers.solve(problem, method=name, x0=first, max_iter=10, **options)
    once = solvers.solve(problem, method=name, max_iter=20, **options)
    assert_allclose(second.x, once.x, rtol=0, atol=1e-12)
    assert second.iterations == 10 and second.state.iteration == 20
    assert [h["iteration"] for h in second.history] == list(range(1, 11))
    assert_allclose(second.objective, once.objective, rtol=1e-12)
    # run options may change between the two runs; the continuation is the same
    third = solvers.solve(problem, method=name, x0=first, max_iter=10, record_kkt=True,
                          **options)
    assert_allclose(third.x, once.x, rtol=0, atol=1e-12)


@pytest.mark.parametrize("name", NAMES)
def test_warm_start_from_a_result_is_no_worse_and_feasible(name):
    dense, problem = _make(4)
    options = _options(name, tol=0.0)
    first = solvers.solve(problem, method=name, max_iter=8, **options)
    second = solvers.solve(problem, method=name, x0=first, max_iter=8, **options)
    _assert_feasible(problem, second.x)
    assert second.objective <= first.objective * (1 + 1e-12) + 1e-15
    # the objective it reports is that of its x, evaluated independently
    assert_allclose(second.objective, 0.5 * np.sum((dense @ second.x - problem.target) ** 2),
                    rtol=1e-6)


def test_a_result_of_another_solver_or_problem_starts_from_its_x():
    _, problem = _make(5)
    pg = solvers.solve(problem, "pg", max_iter=10, tol=0.0, dtype=np.float64)
    # SART from pg's result: the same as SART from pg's x
    a = solvers.solve(problem, "sart", x0=pg, max_iter=5, tol=0.0, dtype=np.float64)
    b = solvers.solve(problem, "sart", x0=pg.x, max_iter=5, tol=0.0, dtype=np.float64)
    assert_allclose(a.x, b.x, rtol=0, atol=1e-14)
    # pg with other hyperparameters (no momentum): restarts at the result's x, does not resume
    c = solvers.solve(problem, "pg", x0=pg, max_iter=5, tol=0.0, dtype=np.float64,
                      acceleration=False)
    d = solvers.solve(problem, "pg", x0=pg.x, max_iter=5, tol=0.0, dtype=np.float64,
                      acceleration=False)
    assert_allclose(c.x, d.x, rtol=0, atol=1e-14)
    assert c.state.iteration == 5
    # the same data in another Problem object: the state is not reused either
    twin = solvers.Problem(problem.matrix, problem.target, problem.fixed_mask,
                           problem.fixed_values)
    e = solvers.solve(twin, "pg", x0=pg, max_iter=5, tol=0.0, dtype=np.float64)
    assert e.state.iteration == 5


def test_sart_warm_start_from_a_result_of_the_issue():
    _, problem = _make(6)
    previous = solvers.solve(problem, "sart", max_iter=7, tol=0.0)
    result = solvers.solve(problem, "sart", x0=previous, max_iter=7, tol=0.0)
    once = solvers.solve(problem, "sart", max_iter=14, tol=0.0)
    assert_allclose(result.x, once.x, rtol=0, atol=1e-6)  # float32 default


# ---------------------------------------------------------------------------------------------
# tol and max_iter


@pytest.mark.parametrize("name", NAMES)
def test_tol_is_the_relative_change_of_the_full_iterate(name):
    _, problem = _make(7)
    x0 = np.full(problem.x_shape, 0.5)
    seen = [solvers.project(x0, problem)]
    result = solvers.solve(problem, method=name, x0=x0, max_iter=5000, tol=1e-4,
                           callback=lambda info: seen.append(np.array(info["x"], np.float64)),
                           **_options(name))
    changes = [_change(new, old) for new, old in zip(seen[1:], seen[:-1])]
    assert_allclose([h["change"] for h in result.history], changes, rtol=1e-6, atol=1e-12)
    assert result.stop_reason == "tol"
    assert changes[-1] < 1e-4 and all(c >= 1e-4 * (1 - 1e-9) for c in changes[:-1])


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("max_iter", [0, 3])
def test_max_iter_is_honoured(name, max_iter):
    _, problem = _make(8)
    x0 = np.random.default_rng(0).uniform(-1, 2, problem.x_shape)
    result = solvers.solve(problem, method=name, x0=x0, max_iter=max_iter, tol=0.0,
                           **_options(name))
    assert result.iterations == max_iter == len(result.history)
    assert result.stop_reason == "max_iter"
    _assert_feasible(problem, result.x)
    if max_iter == 0:
        assert_allclose(result.x, solvers.project(x0, problem), rtol=0, atol=1e-7)


# ---------------------------------------------------------------------------------------------
# Column compaction and the result fields, the same for all


@pytest.mark.parametrize("name", NAMES)
def test_run_iterates_on_the_coupled_columns_only(name):
    _, problem = _make(9)
    x0 = np.random.default_rng(1).uniform(0, 1, problem.x_shape)
    result = solvers.solve(problem, method=name, x0=x0, max_iter=4, tol=0.0, **_options(name))
    assert result.state.x.shape == (28, 3)  # columns 3 and 7 reach no row
    assert result.x.shape == problem.x_shape
    start = solvers.project(x0, problem).astype(result.x.dtype)
    assert_array_equal(result.x[[3, 7]], start[[3, 7]])
    assert result.method == name and result.wall_time_s >= 0
    assert set(result.history[0]) >= {"iteration", "objective", "change", "elapsed_s"}
    # stepping by hand: init_state works on every column of the problem it is given
    solver = solvers.get(name)(**_options(name))
    assert solver.init_state(problem, x0).x.shape == problem.x_shape


def test_sart_compacted_iterates_equal_the_dense_oracle():
    dense, problem = _make(10, fixed_fraction=0.0)
    row = dense.sum(axis=1)[:, None]
    col = dense.sum(axis=0)[:, None]
    w = np.where(row > 0, 1.0 / np.where(row > 0, row, 1.0), 0.0)
    v = np.where(col > 0, 1.0 / np.where(col > 0, col, 1.0), 0.0)
    m = np.full(problem.x_shape, 0.25)
    for _ in range(12):  # eq. S.5 / S.6 on the full dense P, then clamping
        m = np.clip(m - v * (dense.T @ (w * (dense @ m - problem.target))), 0.0, 1.0)
    result = solvers.SART(max_iter=12, tol=0.0, dtype=np.float64).run(
        problem, x0=np.full(problem.x_shape, 0.25))
    assert_allclose(result.x, m, rtol=0, atol=1e-12)
