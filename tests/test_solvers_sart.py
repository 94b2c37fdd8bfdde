"""Tests of solvers.{operators, projection, problem, sart, registry}.

The main oracle is `_dense_sart`, a direct NumPy transcription of eq. S.5 / S.6 of the seed
(Lanman & Luebke 2013, supplement, Appendix E) on a dense copy of P, with explicit `np.where`
weights, then fixing and clamping ("equality and inequality constraints are enforced after each
iteration"). It shares no code with solvers.sart.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose, assert_array_equal
from scipy.optimize import lsq_linear

import solvers
from solvers import (
    SART,
    Problem,
    SolverResult,
    SparseOperator,
    aslinearoperator,
    available,
    projection_box,
    solve,
)
from solvers.errors import OperatorError, OptionError, ProblemError
from solvers.operators import dottest
from solvers.constraints import fix_values, project
from solvers.sart import sart_weights

DTYPES = [np.float32, np.float64]


# ---------------------------------------------------------------------------------------------
# Oracle and problem factories


def _dense_sart(P, r, mask, values, lower, upper, iterations, *, relaxation=1.0,
                weights="full", x0=None):
    """Eq. S.5 / S.6 in float64 on a dense P; returns the list of iterates m^(1..K)."""
    P = np.asarray(P, dtype=np.float64)
    row = P.sum(axis=1)                       # sum_n P_mn
    col = P.sum(axis=0)                       # sum_m P_mn
    if weights == "free":                     # row sums over the free columns, per channel
        row = P @ (~mask).astype(np.float64)  # (M, C)
    else:
        row = row[:, None]
    w = np.where(row > 0, 1.0 / np.where(row > 0, row, 1.0), 0.0)
    v = np.where(col > 0, 1.0 / np.where(col > 0, col, 1.0), 0.0)[:, None]
    m = np.zeros(mask.shape) if x0 is None else np.array(x0, dtype=np.float64)
    m = np.where(mask, values, np.clip(m, lower, upper))
    out = []
    for _ in range(iterations):
        m = m - relaxation * v * (P.T @ (w * (P @ m - r)))
        m = np.clip(m, lower, upper)          # clamping
        m = np.where(mask, values, m)         # fixing
        out.append(m.copy())
    return out


def _random_problem(seed=0, m=40, n=30, c=3, density=0.25, fixed_fraction=0.15,
                    zero_rows=(0, 5), zero_cols=(3, 7), lower=0.0, upper=1.0):
    rng = np.random.default_rng(seed)
    dense = rng.uniform(0.0, 1.0, (m, n)) * (rng.uniform(size=(m, n)) < density)
    dense[list(zero_rows), :] = 0.0
    dense[:, list(zero_cols)] = 0.0
    P = sp.csr_array(dense)
    mask = rng.uniform(size=(n, c)) < fixed_fraction
    lo = np.broadcast_to(lower, (n, c))
    hi = np.broadcast_to(upper, (n, c))
    values = np.where(mask, lo + (hi - lo) * rng.choice([0.0, 1.0, 0.3], size=(n, c)), 0.0)
    target = 1.2 * (dense @ rng.uniform(0.0, 1.0, (n, c)))  # some bounds become active
    return dense, Problem(P, target, mask, values, lower, upper)


def _collect(store):
    def callback(info):
        store.append(np.array(info["x"], dtype=np.float64))
    return callback


# ---------------------------------------------------------------------------------------------
# Agreement with the dense transcription of eq. S.5 / S.6


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_sart_matches_dense_oracle(dtype, seed):
    dense, problem = _random_problem(seed)
    iterates = []
    result = SART(max_iter=30, tol=0.0, dtype=dtype).run(problem, callback=_collect(iterates))
    ref = _dense_sart(dense, problem.target, problem.fixed_mask, problem.fixed_values,
                      0.0, 1.0, 30)
    assert result.x.dtype == dtype
    assert result.iterations == 30 and len(iterates) == 30
    for k in range(5):
        assert_allclose(iterates[k], ref[k], rtol=0, atol=1e-5, err_msg=f"iterate {k + 1}")
    assert_allclose(result.x, ref[-1], rtol=0, atol=1e-5)


@pytest.mark.parametrize("dtype", DTYPES)
def test_relaxation_scales_the_step(dtype):
    dense, problem = _random_problem(3)
    half = SART(relaxation=0.5, max_iter=15, tol=0.0, dtype=dtype).run(problem)
    ref = _dense_sart(dense, problem.target, problem.fixed_mask, problem.fixed_values,
                      0.0, 1.0, 15, relaxation=0.5)
    assert_allclose(half.x, ref[-1], rtol=0, atol=1e-5)
    # First step from the default start: lambda scales the (unclamped) update linearly.
    free_dense, free_problem = _random_problem(4, fixed_fraction=0.0)
    x1 = SART(relaxation=1.0, max_iter=1, tol=0.0, dtype=np.float64).run(
        free_problem, x0=np.full((30, 3), 0.5)).x
    xh = SART(relaxation=0.5, max_iter=1, tol=0.0, dtype=np.float64).run(
        free_problem, x0=np.full((30, 3), 0.5)).x
    interior = (x1 > 0) & (x1 < 1)
    assert interior.sum() > 10
    assert_allclose((xh - 0.5)[interior], 0.5 * (x1 - 0.5)[interior], atol=1e-12)


@pytest.mark.parametrize("dtype", DTYPES)
def test_free_weights_match_oracle_and_differ_from_full(dtype):
    dense, problem = _random_problem(5, fixed_fraction=0.3)
    free = SART(weights="free", max_iter=20, tol=0.0, dtype=dtype).run(problem)
    full = SART(weights="full", max_iter=20, tol=0.0, dtype=dtype).run(problem)
    ref = _dense_sart(dense, problem.target, problem.fixed_mask, problem.fixed_values,
                      0.0, 1.0, 20, weights="free")
    assert_allclose(free.x, ref[-1], rtol=0, atol=1e-5)
    assert np.max(np.abs(free.x.astype(np.float64) - full.x)) > 1e-3

    _, no_fixed = _random_problem(5, fixed_fraction=0.0)
    a = SART(weights="free", max_iter=20, tol=0.0, dtype=dtype).run(no_fixed)
    b = SART(weights="full", max_iter=20, tol=0.0, dtype=dtype).run(no_fixed)
    assert_allclose(a.x, b.x, rtol=0, atol=1e-6 if dtype == np.float32 else 1e-12)


# ---------------------------------------------------------------------------------------------
# Feasibility of every iterate


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("bounds", ["scalar", "array"])
@pytest.mark.parametrize("weights", ["full", "free"])
def test_every_iterate_is_feasible(dtype, bounds, weights):
    n, c = 30, 3
    if bounds == "scalar":
        lower, upper = 0.1, 0.9
    else:
        rng = np.random.default_rng(11)
        lower = rng.uniform(0.0, 0.3, (n, c))
        upper = lower + rng.uniform(0.2, 0.6, (n, c))
    dense, problem = _random_problem(6, fixed_fraction=0.25, lower=lower, upper=upper)
    lo = np.broadcast_to(np.asarray(lower, dtype=dtype), (n, c))
    hi = np.broadcast_to(np.asarray(upper, dtype=dtype), (n, c))
    fixed = problem.fixed_mask
    want = problem.fixed_values.astype(dtype)
    seen = []

    def callback(info):
        x = info["x"]
        assert x.dtype == dtype
        assert_array_equal(x[fixed], want[fixed])
        assert np.all(x >= lo) and np.all(x <= hi)
        assert np.all(np.isfinite(x))
        seen.append(info["iteration"])

    SART(max_iter=25, tol=0.0, dtype=dtype, weights=weights).run(
        problem, x0=np.random.default_rng(0).uniform(-1, 2, (n, c)), callback=callback)
    assert seen == list(range(1, 26))
    # the oracle agrees with array bounds too
    if dtype == np.float64:
        ref = _dense_sart(dense, problem.target, fixed, problem.fixed_values, lower, upper, 10,
                          weights=weights)
        res = SART(max_iter=10, tol=0.0, dtype=dtype, weights=weights).run(problem)
        assert_allclose(res.x, ref[-1], atol=1e-10)


def test_default_start_is_projected_zeros():
    _, problem = _random_problem(7, lower=0.2, upper=0.9)
    state = SART(dtype=np.float64).init_state(problem)
    expect = np.where(problem.fixed_mask, problem.fixed_values, 0.2)
    assert_array_equal(state.x, expect)
    assert state.iteration == 0


# ---------------------------------------------------------------------------------------------
# Convergence on a consistent system


def test_consistent_system_residual_goes_to_zero():
    rng = np.random.default_rng(8)
    m, n, c = 80, 20, 3
    dense = rng.uniform(0.0, 1.0, (m, n)) * (rng.uniform(size=(m, n)) < 0.5)
    assert np.linalg.matrix_rank(dense) == n  # tall, full column rank
    m_star = rng.uniform(0.2, 0.8, (n, c))
    r = dense @ m_star
    problem = Problem(sp.csr_array(dense), r, np.zeros((n, c), bool), np.zeros((n, c)))
    w = 1.0 / dense.sum(axis=1)[:, None]

    weighted, plain = [], []

    def callback(info):
        res = dense @ np.asarray(info["x"], np.float64) - r
        weighted.append(float(np.sum(w * res * res)))
        plain.append(float(np.linalg.norm(res)))

    result = solve(problem, max_iter=3000, tol=0.0, callback=callback, dtype=np.float64)
    rel = np.linalg.norm(dense @ result.x - r) / np.linalg.norm(r)
    assert rel < 1e-3
    assert_allclose(result.x, m_star, atol=1e-2)
    # SART is projected gradient descent on 0.5 ||P x - r||_W^2 in the V^-1 metric with step
    # <= 1/L (||W^1/2 P V^1/2|| <= 1), so the W-weighted residual never increases.
    diffs = np.diff(weighted)
    assert np.all(diffs <= 1e-12 * weighted[0])
    assert np.mean(np.diff(plain) <= 0) > 0.9
    assert result.kkt_residual < 1e-6


# ---------------------------------------------------------------------------------------------
# Zero row / column sums


@pytest.mark.parametrize("dtype", DTYPES)
def test_zero_sums_give_zero_weights_and_no_nan(dtype):
    dense, problem = _random_problem(9, zero_rows=(0, 1, 2), zero_cols=(0, 4, 29))
    w, v = sart_weights(problem.operator, dtype=dtype)
    assert w.shape == (40, 1) and v.shape == (30, 1)
    assert w.dtype == dtype and v.dtype == dtype
    assert np.all(np.isfinite(w)) and np.all(np.isfinite(v))
    assert np.all(w[[0, 1, 2]] == 0) and np.all(v[[0, 4, 29]] == 0)
    assert_allclose(w[3:, 0], 1.0 / dense[3:].sum(axis=1), rtol=1e-6)
    wf, _ = sart_weights(problem.operator, dtype=dtype, free_mask=problem.free_mask)
    assert wf.shape == (40, 3) and np.all(np.isfinite(wf))

    x0 = np.full((30, 3), 0.25)
    res = SART(max_iter=20, tol=0.0, dtype=dtype).run(problem, x0=x0)
    assert np.all(np.isfinite(res.x))
    free_zero_cols = problem.free_mask[[0, 4, 29]]
    assert_array_equal(res.x[[0, 4, 29]][free_zero_cols], dtype(0.25))  # never updated

    zero = Problem(sp.csr_array((5, 4)), np.ones((5, 2)), None, None)
    res = SART(max_iter=3, dtype=dtype).run(zero, x0=np.full((4, 2), 0.5))
    assert np.all(np.isfinite(res.x)) and np.all(res.x == dtype(0.5))
    assert res.stop_reason == "tol"  # nothing moves: change 0 < tol


def test_weights_cached_per_operator():
    calls = []

    class Counting(SparseOperator):
        def row_sums(self):
            calls.append(1)
            return super().row_sums()

    dense, problem = _random_problem(10)
    op = Counting(sp.csr_array(dense), dtype=np.float32)
    p1 = Problem(op, problem.target, problem.fixed_mask, problem.fixed_values)
    p2 = Problem(op, problem.target * 0.5, problem.fixed_mask, problem.fixed_values)
    assert p1.operator is op and p2.operator is op
    solve(p1, max_iter=3)
    solve(p2, max_iter=3)
    solve(p1, max_iter=3, weights="free")
    assert len(calls) == 1


# ---------------------------------------------------------------------------------------------
# Stopping rules, callbacks, warm start, history


def test_tol_stopping():
    _, problem = _random_problem(12)
    res = SART(max_iter=5000, tol=1e-4, dtype=np.float64).run(problem)
    assert res.stop_reason == "tol" and res.converged
    assert 1 < res.iterations < 5000
    assert res.history[-1]["change"] < 1e-4 <= res.history[-2]["change"]


@pytest.mark.parametrize("max_iter", [0, 1, 7])
def test_max_iter_honoured_exactly(max_iter):
    _, problem = _random_problem(13)
    res = solve(problem, max_iter=max_iter, tol=0.0)
    assert res.iterations == max_iter and len(res.history) == max_iter
    assert res.stop_reason == "max_iter" and not res.converged
    assert [h["iteration"] for h in res.history] == list(range(1, max_iter + 1))


def test_callback_stops_at_that_iteration():
    _, problem = _random_problem(14)
    seen = []

    def callback(info):
        seen.append(np.array(info["x"]))
        return info["iteration"] == 4

    res = solve(problem, max_iter=50, tol=0.0, callback=callback)
    assert res.stop_reason == "callback" and not res.converged
    assert res.iterations == 4 and len(seen) == 4 and len(res.history) == 4
    assert_array_equal(res.x, seen[-1])


def test_callback_cannot_modify_the_iterate():
    _, problem = _random_problem(14)

    def callback(info):
        with pytest.raises(ValueError):
            info["x"][0, 0] = 5.0

    solve(problem, max_iter=2, callback=callback)


@pytest.mark.parametrize("weights", ["full", "free"])
def test_warm_start_equals_one_long_run(weights):
    _, problem = _random_problem(15)
    opts = dict(tol=0.0, dtype=np.float64, weights=weights)
    first = SART(max_iter=10, **opts).run(problem)
    second = SART(max_iter=10, **opts).run(problem, x0=first.x)
    once = SART(max_iter=20, **opts).run(problem)
    assert_allclose(second.x, once.x, rtol=0, atol=1e-12)
    assert_allclose(second.objective, once.objective, rtol=1e-12)


def test_history_objective_is_that_of_the_new_iterate():
    dense, problem = _random_problem(16)
    xs = []
    res = SART(max_iter=6, tol=0.0, dtype=np.float64).run(problem, callback=_collect(xs))
    for entry, x in zip(res.history, xs):
        expect = 0.5 * np.sum((dense @ x - problem.target) ** 2)
        assert_allclose(entry["objective"], expect, rtol=1e-12)
        assert set(entry) >= {"iteration", "objective", "change", "elapsed_s"}
    assert_allclose(res.objective, 0.5 * np.sum((dense @ res.x - problem.target) ** 2),
                    rtol=1e-12)
    assert res.method == "sart" and res.wall_time_s >= 0
    x, state = res  # jaxopt-style unpacking
    assert x is res.x and state.iteration == 6
    quiet = SART(max_iter=2, record_objective=False, record_kkt=True).run(problem)
    assert quiet.history[0]["objective"] is None
    assert quiet.history[0]["kkt_residual"] >= 0


def test_update_recomputes_when_given_another_iterate():
    _, problem = _random_problem(17)
    solver = SART(dtype=np.float64)
    state = solver.init_state(problem)
    other = project(np.full(problem.x_shape, 0.5), problem)
    before = other.copy()
    x1, _ = solver.update(other, state, problem)
    fresh = solver.init_state(problem, x0=other)
    x2, _ = solver.update(fresh.x, fresh, problem)
    assert_allclose(x1, x2, atol=1e-14)
    assert_array_equal(other, before)  # caller's array untouched


# ---------------------------------------------------------------------------------------------
# Problem validation and registry errors


def test_problem_validation_errors():
    P = sp.csr_array(np.ones((4, 3)))
    ok_mask = np.zeros((3, 2), bool)
    with pytest.raises(ProblemError, match=r"target must have shape.*got \(5, 2\)"):
        Problem(P, np.zeros((5, 2)), ok_mask, np.zeros((3, 2)))
    with pytest.raises(ProblemError, match=r"fixed_mask must have shape \(3, 2\).*got \(3, 3\)"):
        Problem(P, np.zeros((4, 2)), np.zeros((3, 3), bool), np.zeros((3, 3)))
    with pytest.raises(ProblemError, match=r"fixed_mask must have shape.*got \(2, 2\)"):
        Problem(P, np.zeros((4, 2)), np.zeros((2, 2), bool), np.zeros((2, 2)))
    with pytest.raises(ProblemError, match=r"fixed_values must have shape.*got \(3, 1\)"):
        Problem(P, np.zeros((4, 2)), ok_mask, np.zeros((3, 1)))
    mask = ok_mask.copy()
    mask[1, 0] = True
    with pytest.raises(ProblemError, match=r"outside the bounds.*fixed_values\(1, 0\) = 1\.5"):
        Problem(P, np.zeros((4, 2)), mask, np.where(mask, 1.5, 0.0))
    with pytest.raises(ProblemError, match="outside the bounds"):
        Problem(P, np.zeros((4, 2)), mask, np.where(mask, 0.1, 0.0), lower=0.2)
    with pytest.raises(ProblemError, match="lower must not exceed upper"):
        Problem(P, np.zeros((4, 2)), ok_mask, np.zeros((3, 2)), lower=0.8, upper=0.2)
    with pytest.raises(ProblemError, match=r"upper must be .*broadcastable to \(3, 2\).*\(4,\)"):
        Problem(P, np.zeros((4, 2)), ok_mask, np.zeros((3, 2)), upper=np.ones(4))
    with pytest.raises(ProblemError, match="NaN or infinite"):
        Problem(P, np.full((4, 2), np.nan), ok_mask, np.zeros((3, 2)))
    with pytest.raises(ProblemError, match="fixed_values is required"):
        Problem(P, np.zeros((4, 2)), mask, None)
    problem = Problem(P, np.zeros((4, 2)), ok_mask, np.zeros((3, 2)))
    with pytest.raises(ProblemError, match=r"x0 must have shape \(3, 2\), got \(3,\)"):
        solve(problem, x0=np.zeros(3))
    with pytest.raises(ProblemError, match=r"x must have shape"):
        problem.objective(np.zeros((2, 2)))
    assert issubclass(ProblemError, ValueError)


def test_unknown_method_lists_available():
    _, problem = _random_problem(18)
    with pytest.raises(ProblemError, match=r"unknown solver 'nope'; available: .*sart"):
        solve(problem, method="nope")
    assert "sart" in available() and available() == sorted(available())


def test_registry_register_and_options():
    _, problem = _random_problem(19)
    assert solvers.get("SART") is SART
    solvers.register("sart-half", lambda **kw: SART(relaxation=0.5, **kw))
    try:
        assert "sart-half" in available()
        res = solve(problem, method="sart-half", max_iter=3, tol=0.0)
        assert res.iterations == 3
        with pytest.raises(ProblemError, match="already registered"):
            solvers.register("sart-half", lambda **kw: SART(**kw))
    finally:
        solvers.unregister("sart-half")
    assert "sart-half" not in available()
    with pytest.raises(OptionError, match="invalid options for solver 'sart'"):
        solve(problem, bogus=1)
    with pytest.raises(OptionError, match=r"relaxation must lie in \(0, 2\)"):
        SART(relaxation=2.5)
    with pytest.raises(OptionError, match="weights must be"):
        SART(weights="half")
    with pytest.raises(OptionError, match="dtype must be"):
        SART(dtype=np.int32)
    with pytest.raises(OptionError, match="max_iter must be >= 0"):
        SART(max_iter=-1)


# ---------------------------------------------------------------------------------------------
# Operators and projections


@pytest.mark.parametrize("dtype", DTYPES)
def test_sparse_operator_dottest_and_sums(dtype):
    dense, _ = _random_problem(20)
    op = SparseOperator(sp.csr_matrix(dense), dtype=dtype)
    assert op.shape == (40, 30) and op.dtype == dtype
    assert dottest(op, channels=3, rng=0)
    assert dottest(op, channels=1, rng=1)
    assert_allclose(op.row_sums(), dense.sum(axis=1), rtol=1e-6)
    assert_allclose(op.col_sums(), dense.sum(axis=0), rtol=1e-6)
    assert op.row_sums().dtype == dtype
    x = np.random.default_rng(0).uniform(size=(30, 3)).astype(dtype)
    assert op.matvec(x).dtype == dtype
    assert_allclose(op.matvec(x), dense @ x, rtol=1e-5)
    assert_allclose(op.rmatvec(dense @ x), dense.T @ (dense @ x), rtol=1e-5)
    assert op.matvec(x[:, 0]).shape == (40,)
    assert op.rmatvec(np.ones(40, dtype)).shape == (30,)
    with pytest.raises(OperatorError, match=r"shape \(30, C\) or \(30,\), got \(29, 3\)"):
        op.matvec(np.ones((29, 3)))
    assert op.astype(np.float64).astype(dtype) is op


def test_dottest_detects_a_wrong_adjoint():
    class Wrong:
        shape = (4, 3)
        dtype = np.dtype(np.float64)
        A = np.arange(12.0).reshape(4, 3)

        def matvec(self, x):
            return self.A @ x

        def rmatvec(self, y):
            return 2.0 * self.A.T @ y

    with pytest.raises(AssertionError, match="dot test failed"):
        dottest(Wrong(), rng=0)
    assert dottest(Wrong(), rng=0, raise_error=False) is False


def test_aslinearoperator_accepts_sparse_dense_and_protocol():
    dense, problem = _random_problem(21)
    from_sparse = aslinearoperator(sp.csr_array(dense))
    from_dense = aslinearoperator(dense)
    assert isinstance(from_sparse, SparseOperator) and from_dense.dtype == np.float64
    assert aslinearoperator(from_sparse) is from_sparse
    x = np.random.default_rng(1).uniform(size=(30, 3))
    assert_allclose(from_dense.matvec(x), from_sparse.matvec(x))
    with pytest.raises(OperatorError, match="2-D"):
        aslinearoperator(np.ones(3))
    with pytest.raises(OperatorError, match="expected a scipy sparse matrix"):
        aslinearoperator("P")

    class Dense:  # protocol only: no row_sums / col_sums / astype
        def __init__(self, a):
            self.a, self.shape, self.dtype = a, a.shape, a.dtype

        def matvec(self, x):
            return self.a @ x

        def rmatvec(self, y):
            return self.a.T @ y

    proto = Problem(Dense(dense), problem.target, problem.fixed_mask, problem.fixed_values)
    a = SART(max_iter=10, tol=0.0, dtype=np.float64).run(proto)
    b = SART(max_iter=10, tol=0.0, dtype=np.float64).run(problem)
    assert_allclose(a.x, b.x, atol=1e-12)


def test_one_dimensional_inputs():
    dense, _ = _random_problem(22, c=1)
    rng = np.random.default_rng(2)
    mask = rng.uniform(size=30) < 0.2
    values = np.where(mask, 1.0, 0.0)
    target = dense @ rng.uniform(size=30)
    problem = Problem(sp.csr_array(dense), target, mask, values, lower=0.0, upper=np.ones(30))
    assert problem.n_channels == 1 and problem.target.shape == (40, 1)
    assert problem.fixed_mask.shape == (30, 1)
    res = solve(problem, max_iter=10, tol=0.0, dtype=np.float64)
    ref = _dense_sart(dense, target[:, None], mask[:, None], values[:, None], 0.0, 1.0, 10)
    assert res.x.shape == (30, 1)
    assert_allclose(res.x, ref[-1], atol=1e-10)
    solve(problem, x0=np.zeros(30), max_iter=1)


def test_projections():
    x = np.array([[-0.5, 0.5], [1.5, 0.2]])
    assert_array_equal(projection_box(x, (0.0, 1.0)), [[0.0, 0.5], [1.0, 0.2]])
    lo = np.array([[0.0, 0.6], [0.0, 0.0]])
    hi = np.array([[1.0, 1.0], [1.2, 0.1]])
    assert_array_equal(projection_box(x, (lo, hi)), [[0.0, 0.6], [1.2, 0.1]])
    assert_array_equal(x, [[-0.5, 0.5], [1.5, 0.2]])  # not modified
    out = projection_box(x, (0.0, 1.0), out=x)
    assert out is x and x.max() == 1.0
    x32 = np.array([0.3, 2.0], np.float32)
    assert projection_box(x32, (0.0, 1.0)).dtype == np.float32
    mask = np.array([[True, False], [False, True]])
    vals = np.array([[0.9, 0.0], [0.0, 0.4]])
    fixed = fix_values(np.zeros((2, 2)), mask, vals)
    assert_array_equal(fixed, [[0.9, 0.0], [0.0, 0.4]])
    problem = Problem(sp.eye_array(2, format="csr"), np.zeros((2, 2)), mask, vals)
    assert_array_equal(project(np.full((2, 2), 3.0), problem), [[0.9, 1.0], [1.0, 0.4]])


# ---------------------------------------------------------------------------------------------
# Projected-gradient residual


def _lsq_reference(dense, target, mask, values):
    """Per channel, scipy.optimize.lsq_linear on the free columns with bounds (0, 1)."""
    n, c = mask.shape
    x = np.where(mask, values, 0.0)
    for ch in range(c):
        free = ~mask[:, ch]
        rhs = target[:, ch] - dense[:, ~free] @ values[~free, ch]
        sol = lsq_linear(dense[:, free], rhs, bounds=(0.0, 1.0), method="bvls", tol=1e-14)
        x[free, ch] = sol.x
    return x


def test_kkt_residual_zero_at_optimum_positive_elsewhere():
    dense, problem = _random_problem(23, fixed_fraction=0.0)
    x_opt = _lsq_reference(dense, problem.target, problem.fixed_mask, problem.fixed_values)
    assert problem.kkt_residual(x_opt) < 1e-8
    assert problem.kkt_residual(np.full((30, 3), 0.5)) > 1e-2
    g = problem.gradient(x_opt)
    assert_allclose(g, dense.T @ (dense @ x_opt - problem.target), atol=1e-12)
    assert_allclose(problem.objective(x_opt),
                    0.5 * np.sum((dense @ x_opt - problem.target) ** 2), rtol=1e-12)


def test_kkt_residual_ignores_fixed_entries():
    dense, problem = _random_problem(24, fixed_fraction=0.3)
    x_opt = _lsq_reference(dense, problem.target, problem.fixed_mask, problem.fixed_values)
    assert problem.kkt_residual(x_opt) < 1e-8
    # the gradient at fixed entries need not vanish: the measure would be large if counted
    g = problem.gradient(x_opt)
    step = np.clip(x_opt - g, 0, 1) - x_opt
    assert np.max(np.abs(step[problem.fixed_mask])) > 1e-3
    everything_fixed = Problem(problem.operator, problem.target, np.ones((30, 3), bool),
                               np.zeros((30, 3)))
    assert everything_fixed.kkt_residual(np.zeros((30, 3))) == 0.0


# ---------------------------------------------------------------------------------------------
# Property test


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    m=st.integers(1, 25),
    n=st.integers(1, 25),
    c=st.integers(1, 3),
    density=st.floats(0.0, 1.0),
    fixed_fraction=st.floats(0.0, 1.0),
    seed=st.integers(0, 2**32 - 1),
    weights=st.sampled_from(["full", "free"]),
    dtype=st.sampled_from(DTYPES),
    relaxation=st.floats(0.1, 1.9),
)
def test_property_iterates_feasible(m, n, c, density, fixed_fraction, seed, weights, dtype,
                                    relaxation):
    rng = np.random.default_rng(seed)
    dense = rng.uniform(0.0, 3.0, (m, n)) * (rng.uniform(size=(m, n)) < density)
    mask = rng.uniform(size=(n, c)) < fixed_fraction
    values = np.where(mask, rng.uniform(size=(n, c)), 0.0)
    target = rng.uniform(-1.0, 5.0, (m, c))
    problem = Problem(sp.csr_array(dense), target, mask, values)
    want = values.astype(dtype)

    def callback(info):
        x = info["x"]
        assert np.all(np.isfinite(x))
        assert np.all((x >= 0) & (x <= 1))
        assert_array_equal(x[mask], want[mask])

    res = SART(max_iter=8, tol=0.0, dtype=dtype, weights=weights, relaxation=relaxation).run(
        problem, x0=rng.uniform(-1, 2, (n, c)), callback=callback)
    assert np.isfinite(res.objective) and np.isfinite(res.kkt_residual)
    assert isinstance(res, SolverResult) and res.iterations == 8


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_reciprocal_weights_in_chunks_equal_the_one_pass_rule(monkeypatch, dtype):
    from solvers import sart as sart_module

    monkeypatch.setattr(sart_module, "_RECIPROCAL_CHUNK", 7)
    rng = np.random.default_rng(3)
    sums = rng.uniform(0.0, 3.0, (53, 1))
    sums[[0, 8, 21]] = 0.0
    sums[[5, 30]] = 1e-300  # reciprocal overflows float32 (and float64 at 1e-309)
    sums[11] = -1.0
    sums[40] = np.nan
    ok = sums > 1.0 / float(np.finfo(dtype).max)
    expected = np.zeros(sums.shape)
    np.divide(1.0, sums, out=expected, where=ok)
    got = sart_module.reciprocal_weights(sums, dtype)
    assert got.dtype == dtype and got.shape == (53, 1)
    np.testing.assert_array_equal(got, expected.astype(dtype))
