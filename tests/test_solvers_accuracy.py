"""Accuracy and API contract of every solver: projected gradient, L-BFGS-B, the jaxopt backends,
the reference optimum, and SART's weighted fixed point.

Oracles, independent of the package's code:

- `_lsq_oracle`: `scipy.optimize.lsq_linear` ('bvls', tol 1e-14) per channel on the FREE columns
  of a dense copy of P, with the fixed entries moved to the right-hand side; the optimum of eq.
  S.4 (Lanman & Luebke 2013, supplement, Appendix E).
- the same on the row-weighted system `W^1/2 P`, `W^1/2 r`, with `w_m = 1 / sum_n P_mn` (eq. S.6),
  or from the free columns only: the problem SART's fixed point solves.

The jaxopt tests use one problem shape (40 x 28 coupled columns x 3), so jaxopt compiles once.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose, assert_array_equal
from scipy.optimize import lsq_linear

import solvers
from solvers import LBFGSB, SART, Problem, ProjectedGradient, Reference, project
from solvers.base import lipschitz_constant, start_point
from solvers.compaction import Subproblem, coupled_columns
from solvers.errors import OptionError, ProblemError

JAXOPT = solvers.JAXOPT_AVAILABLE
ITERATIVE = ["pg", "lbfgsb"] + (["jaxopt-pg", "jaxopt-lbfgsb"] if JAXOPT else [])
EQ_S4 = ITERATIVE + ["reference"]

#: Options that drive each solver to its optimum on the small test problems.
TIGHT = {
    "pg": dict(dtype=np.float64, max_iter=20000, tol=0.0, kkt_tol=1e-11),
    "lbfgsb": dict(max_iter=3000, tol=0.0, kkt_tol=1e-11),
    "jaxopt-pg": dict(max_iter=20000, tol=0.0, kkt_tol=1e-11),
    "jaxopt-lbfgsb": dict(max_iter=3000, tol=0.0, kkt_tol=1e-11),
    "reference": dict(),
    "reference-accelerated": dict(strategy="accelerated", kkt_tol=1e-11),
}


def _solve(name, problem, **overrides):
    method, options = name, dict(TIGHT.get(name, {}))
    if name == "reference-accelerated":
        method = "reference"
    options.update(overrides)
    return solvers.solve(problem, method=method, **options)


# ---------------------------------------------------------------------------------------------
# Problems and oracles


def _make(seed=0, m=40, n=30, c=3, density=0.3, fixed_fraction=0.15, zero_rows=(0, 5),
          zero_cols=(3, 7), lower=0.0, upper=1.0, spread=0.5, noise=0.3):
    """A random instance with inconsistent targets, active bounds and fixed entries."""
    rng = np.random.default_rng(seed)
    dense = rng.uniform(0.0, 1.0, (m, n)) * (rng.uniform(size=(m, n)) < density)
    dense[list(zero_rows), :] = 0.0
    dense[:, list(zero_cols)] = 0.0
    mask = rng.uniform(size=(n, c)) < fixed_fraction
    lo = np.broadcast_to(lower, (n, c))
    hi = np.broadcast_to(upper, (n, c))
    values = np.where(mask, lo + (hi - lo) * rng.choice([0.0, 1.0, 0.3], size=(n, c)), 0.0)
    u = rng.uniform(-spread, 1.0 + spread, (n, c))           # outside [0, 1]: bounds active
    target = dense @ u + noise * rng.standard_normal((m, c))  # not in the range: inconsistent
    return dense, Problem(sp.csr_array(dense), target, mask, values, lower, upper)


def _lsq_oracle(dense, problem, row_weights=None):
    """Per channel lsq_linear on the free columns; returns (x, objective it minimises)."""
    target, mask, values = problem.target, problem.fixed_mask, problem.fixed_values
    n, c = mask.shape
    lo = np.broadcast_to(problem.lower, (n, c))
    hi = np.broadcast_to(problem.upper, (n, c))
    x = np.where(mask, values, 0.0)
    total = 0.0
    for ch in range(c):
        sw = np.ones(dense.shape[0]) if row_weights is None else np.sqrt(
            np.broadcast_to(row_weights, target.shape)[:, ch])
        free = ~mask[:, ch]
        rhs = target[:, ch] - dense[:, ~free] @ values[~free, ch]
        if free.any():
            # BVLS can stop at its iteration cap short of the optimum (hypothesis found a 5 x 5
            # case, seed 160965, 8 % above it): keep the better of BVLS and an exact TRF
            sol = min((lsq_linear(sw[:, None] * dense[:, free], sw * rhs,
                                  bounds=(lo[free, ch], hi[free, ch]), **how)
                       for how in ({"method": "bvls", "tol": 1e-14},
                                   {"method": "trf", "tol": 1e-15, "lsq_solver": "exact", "max_iter": 10000})),
                      key=lambda s: s.cost)
            x[free, ch] = sol.x
            total += 0.5 * float(np.sum(sol.fun ** 2))
        else:
            total += 0.5 * float(np.sum((sw * rhs) ** 2))
    return x, total


def _weighted_objective(dense, problem, x, w):
    res = dense @ np.asarray(x, np.float64) - problem.target
    return 0.5 * float(np.sum(np.broadcast_to(w, res.shape) * res * res))


def _sart_weights(dense, mask, kind):
    row = dense @ (~mask).astype(float) if kind == "free" else dense.sum(axis=1)[:, None]
    return np.where(row > 0, 1.0 / np.where(row > 0, row, 1.0), 0.0)


def _rel_gap(value, optimum, scale):
    return (value - optimum) / max(optimum, 1e-12 * scale, 1e-300)


def _assert_feasible(problem, x):
    """Fixed values exact and bounds held, both as cast to the iterate's dtype (the solvers'
    stated policy, as for SART)."""
    x = np.asarray(x)
    lo = np.broadcast_to(np.asarray(problem.lower, dtype=x.dtype), x.shape)
    hi = np.broadcast_to(np.asarray(problem.upper, dtype=x.dtype), x.shape)
    assert np.all(np.isfinite(x))
    assert np.all(x >= lo) and np.all(x <= hi)
    want = problem.fixed_values.astype(x.dtype)
    assert_array_equal(x[problem.fixed_mask], want[problem.fixed_mask])


# ---------------------------------------------------------------------------------------------
# Every solver reaches the optimum of the objective it minimises


@pytest.mark.parametrize("name", EQ_S4 + ["reference-accelerated"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_reaches_the_lsq_linear_optimum(name, seed):
    dense, problem = _make(seed)
    _, f_star = _lsq_oracle(dense, problem)
    result = _solve(name, problem)
    _assert_feasible(problem, result.x)
    gap = _rel_gap(result.objective, f_star, 1.0)
    assert -1e-9 <= gap <= 1e-4, f"{name}: objective {result.objective!r} vs optimum {f_star!r}"
    assert result.method == ("reference" if name.startswith("reference") else name)
    assert_allclose(result.kkt_residual, problem.kkt_residual(result.x), rtol=1e-9, atol=1e-15)
    assert result.kkt_residual < 1e-6


@pytest.mark.parametrize("name", EQ_S4)
def test_array_bounds(name):
    rng = np.random.default_rng(4)
    lower = rng.uniform(0.0, 0.3, (30, 3))
    upper = lower + rng.uniform(0.2, 0.6, (30, 3))
    dense, problem = _make(5, lower=lower, upper=upper)
    _, f_star = _lsq_oracle(dense, problem)
    result = _solve(name, problem)
    _assert_feasible(problem, result.x)
    assert _rel_gap(result.objective, f_star, 1.0) <= 1e-4


@pytest.mark.parametrize("weights", ["full", "free"])
def test_sart_fixed_point_minimises_the_row_weighted_residual(weights):
    dense, problem = _make(6, m=45, density=0.6, zero_rows=(0,), zero_cols=(2,))
    w = _sart_weights(dense, problem.fixed_mask, weights)
    _, fw_star = _lsq_oracle(dense, problem, row_weights=w)
    result = SART(max_iter=20000, tol=1e-13, dtype=np.float64, weights=weights).run(problem)
    _assert_feasible(problem, result.x)
    fw = _weighted_objective(dense, problem, result.x, w)
    assert _rel_gap(fw, fw_star, 1.0) <= 1e-4
    # ... which is not eq. S.4's optimum: the unweighted objective is measurably above it
    _, f_star = _lsq_oracle(dense, problem)
    assert _rel_gap(result.objective, f_star, 1.0) > 1e-3


# ---------------------------------------------------------------------------------------------
# Property tests (hypothesis) over sizes, defect fractions and bound activity

_shapes = dict(
    m=st.integers(1, 14), n=st.integers(1, 14), c=st.integers(1, 3),
    density=st.floats(0.0, 1.0), fixed_fraction=st.floats(0.0, 1.0),
    spread=st.floats(0.0, 1.5), seed=st.integers(0, 2**32 - 1),
)


def _hyp_problem(m, n, c, density, fixed_fraction, spread, seed):
    return _make(seed, m=m, n=n, c=c, density=density, fixed_fraction=fixed_fraction,
                 zero_rows=(), zero_cols=(), spread=spread)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(name=st.sampled_from(["pg", "lbfgsb", "reference", "reference-accelerated"]), **_shapes)
def test_property_eq_s4_optimum(name, m, n, c, density, fixed_fraction, spread, seed):
    dense, problem = _hyp_problem(m, n, c, density, fixed_fraction, spread, seed)
    _, f_star = _lsq_oracle(dense, problem)
    result = _solve(name, problem)
    _assert_feasible(problem, result.x)
    scale = 1.0 + float(np.sum(problem.target ** 2))
    assert _rel_gap(result.objective, f_star, scale) <= 1e-4
    # the certificate is a valid bound on the distance to the optimum
    assert result.objective - f_star <= problem.duality_gap(result.x) + 1e-10 * scale


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(weights=st.sampled_from(["full", "free"]), **_shapes)
def test_property_sart_weighted_optimum(weights, m, n, c, density, fixed_fraction, spread, seed):
    dense, problem = _hyp_problem(m, n, c, density, fixed_fraction, spread, seed)
    w = _sart_weights(dense, problem.fixed_mask, weights)
    _, fw_star = _lsq_oracle(dense, problem, row_weights=w)
    # slow cases exist (m=4, n=13, c=2, density 0.89, seed 4 stops on tol after 32,136
    # iterations); the tolerance ends the usual ones within a few thousand
    result = SART(max_iter=100000, tol=1e-14, dtype=np.float64, weights=weights).run(problem)
    _assert_feasible(problem, result.x)
    fw = _weighted_objective(dense, problem, result.x, w)
    scale = 1.0 + float(np.sum(problem.target ** 2))
    assert _rel_gap(fw, fw_star, scale) <= 1e-4


@pytest.mark.skipif(not JAXOPT, reason="jax / jaxopt not installed")
@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(name=st.sampled_from(["jaxopt-pg", "jaxopt-lbfgsb"]), fixed_fraction=st.floats(0.0, 0.6),
       spread=st.floats(0.0, 1.5), seed=st.integers(0, 2**32 - 1))
def test_property_jaxopt_optimum(name, fixed_fraction, spread, seed):
    # one shape (40 x 28 x 3) for every example: jaxopt compiles once
    dense, problem = _make(seed, fixed_fraction=fixed_fraction, spread=spread)
    _, f_star = _lsq_oracle(dense, problem)
    result = _solve(name, problem)
    _assert_feasible(problem, result.x)
    assert _rel_gap(result.objective, f_star, 1.0) <= 1e-4


@settings(max_examples=40, deadline=None)
@given(**_shapes)
def test_property_duality_gap_bounds_the_objective_gap(m, n, c, density, fixed_fraction, spread,
                                                       seed):
    dense, problem = _hyp_problem(m, n, c, density, fixed_fraction, spread, seed)
    x_star, f_star = _lsq_oracle(dense, problem)
    x = project(np.random.default_rng(seed).uniform(-0.5, 1.5, problem.x_shape), problem)
    scale = 1.0 + float(np.sum(problem.target ** 2))
    assert problem.objective(x) - f_star <= problem.duality_gap(x) + 1e-10 * scale
    assert problem.duality_gap(x_star) <= 1e-7 * scale


# ---------------------------------------------------------------------------------------------
# tol, max_iter, callback and warm starts are honoured exactly by every solver

ALL = ITERATIVE + ["sart"]


def _loose(name):
    return {"dtype": np.float64} if name in ("pg", "sart") else {}


@pytest.mark.parametrize("name", ALL)
def test_tol_is_honoured_exactly(name):
    _, problem = _make(12)
    tol = 1e-4
    result = solvers.solve(problem, method=name, max_iter=5000, tol=tol, **_loose(name))
    changes = [h["change"] for h in result.history]
    assert result.stop_reason == "tol" and result.converged
    assert changes[-1] < tol and all(c >= tol for c in changes[:-1])
    assert result.iterations == len(result.history) > 1


@pytest.mark.parametrize("name", ITERATIVE + ["reference-accelerated"])
def test_kkt_tol_is_honoured_exactly(name):
    _, problem = _make(13)
    kkt_tol = 1e-5
    extra = {"kkt_every": 1} if name == "reference-accelerated" else _loose(name)
    result = _solve(name, problem, max_iter=5000, tol=0.0, kkt_tol=kkt_tol, **extra)
    kkts = [h["kkt_residual"] for h in result.history]
    assert result.stop_reason == "tol"
    assert kkts[-1] < kkt_tol and all(k >= kkt_tol for k in kkts[:-1])


def test_reference_checks_kkt_every_k_iterations():
    _, problem = _make(13)
    result = Reference(strategy="accelerated", kkt_tol=1e-5, kkt_every=7).run(problem)
    assert result.iterations % 7 == 0
    checked = [h for h in result.history if "kkt_residual" in h]
    assert [h["iteration"] for h in checked] == list(range(7, result.iterations + 1, 7))


@pytest.mark.parametrize("name", ALL)
@pytest.mark.parametrize("max_iter", [0, 1, 6])
def test_max_iter_is_honoured_exactly(name, max_iter):
    _, problem = _make(14)
    result = solvers.solve(problem, method=name, max_iter=max_iter, tol=0.0, **_loose(name))
    assert result.iterations == max_iter == len(result.history)
    assert result.stop_reason == "max_iter" and not result.converged
    assert [h["iteration"] for h in result.history] == list(range(1, max_iter + 1))
    _assert_feasible(problem, result.x)


@pytest.mark.parametrize("name", ALL)
def test_callback_stop_is_honoured_exactly(name):
    rng = np.random.default_rng(3)
    lower = rng.uniform(0.0, 0.3, (30, 3))
    _, problem = _make(15, lower=lower, upper=lower + 0.5)
    seen = []

    def callback(info):
        x = info["x"]
        assert x.shape == problem.x_shape and not x.flags.writeable
        _assert_feasible(problem, x)
        assert info["residual"].shape == problem.target.shape
        assert_allclose(info["residual"], problem.residual(x), atol=1e-5)
        assert set(info) >= {"iteration", "objective", "change", "elapsed_s", "state"}
        seen.append(np.array(x))
        return info["iteration"] == 3

    x0 = rng.uniform(-1.0, 2.0, problem.x_shape)
    result = solvers.solve(problem, method=name, x0=x0, max_iter=50, tol=0.0, callback=callback)
    assert result.stop_reason == "callback" and not result.converged
    assert result.iterations == 3 == len(seen) == len(result.history)
    assert_array_equal(result.x, seen[-1])


@pytest.mark.parametrize("name", EQ_S4)
def test_warm_start_from_the_optimum_stays_there(name):
    dense, problem = _make(16)
    cold = _solve(name, problem)
    warm = _solve(name, problem, x0=cold.x)
    assert warm.iterations <= max(3, cold.iterations // 4)
    assert warm.objective <= cold.objective * (1 + 1e-9) + 1e-12
    _assert_feasible(problem, warm.x)


@pytest.mark.parametrize("name", ITERATIVE)
def test_warm_start_is_projected_and_used(name):
    _, problem = _make(17)
    rng = np.random.default_rng(5)
    x0 = rng.uniform(-1.0, 2.0, problem.x_shape)
    result = solvers.solve(problem, method=name, x0=x0, max_iter=3, tol=0.0, **_loose(name))
    expected_start = project(x0, problem)
    # columns 3 and 7 of P are zero: no solver moves them, so they keep the projected start
    assert_allclose(result.x[[3, 7]], expected_start[[3, 7]], rtol=0, atol=1e-7)
    solver = solvers.get(name)(**_loose(name))
    state = solver.init_state(problem, x0)
    assert_allclose(state.full_x(), expected_start, rtol=0, atol=1e-7)
    with pytest.raises(ProblemError, match=r"x0 must have shape \(30, 3\)"):
        solvers.solve(problem, method=name, x0=np.zeros((29, 3)))
    with pytest.raises(ProblemError, match="NaN or infinite"):
        solvers.solve(problem, method=name, x0=np.full((30, 3), np.nan))


@pytest.mark.parametrize("solver", [ProjectedGradient(dtype=np.float64, tol=0.0, max_iter=10),
                                    Reference(strategy="accelerated", kkt_tol=0.0, max_iter=10)])
def test_resuming_a_result_continues_exactly(solver):
    _, problem = _make(18)
    first = solver.run(problem)
    second = solver.run(problem, x0=first)
    once = type(solver)(**{**solver.__dict__, "max_iter": 20}).run(problem)
    assert_allclose(second.x, once.x, rtol=0, atol=1e-12)
    # a different problem object, or a bare array, restarts the momentum instead
    restarted = solver.run(problem, x0=first.x)
    assert np.max(np.abs(restarted.x - once.x)) > 1e-9


def test_lbfgsb_update_is_one_iteration_from_an_empty_memory():
    _, problem = _make(19)
    solver = LBFGSB(tol=0.0)
    state = solver.init_state(problem)
    _, state1 = solver.update(state.x, state, problem)
    one = LBFGSB(max_iter=1, tol=0.0).run(problem)
    assert_allclose(state1.full_x(), one.x, atol=1e-12)
    assert state1.iteration == 1 and state1.objective < state.objective


# ---------------------------------------------------------------------------------------------
# The coupled subproblem and the Lipschitz estimate


def test_subproblem_drops_zero_columns_and_keeps_the_full_change():
    dense, problem = _make(20)
    columns, reduced = coupled_columns(problem.operator)
    assert 3 not in columns and 7 not in columns and len(columns) == 28
    assert reduced.shape == (40, 28)
    assert coupled_columns(problem.operator)[1] is reduced  # cached per operator
    x = start_point(problem, np.full(problem.x_shape, 0.4), np.float64)
    sub = Subproblem.of(problem, x)
    assert sub.belongs_to(problem)
    y = sub.restrict(x) + 0.01
    full_y = sub.expand(y)
    assert_allclose(full_y[[3, 7]], x[[3, 7]])
    assert_allclose(sub.relative_change(y, sub.restrict(x)),
                    np.linalg.norm(full_y - x) / np.linalg.norm(x), rtol=1e-12)
    assert_allclose(sub.problem.kkt_residual(sub.restrict(x)), problem.kkt_residual(x),
                    rtol=1e-12)


def test_protocol_operator_is_solved_without_reduction():
    dense, problem = _make(21)

    # protocol only (no .matrix, so nothing is dropped; not even weak-referenceable)
    operator = SimpleNamespace(shape=dense.shape, dtype=dense.dtype, matvec=lambda x: dense @ x,
                               rmatvec=lambda y: dense.T @ y)
    proto = Problem(operator, problem.target, problem.fixed_mask, problem.fixed_values)
    assert coupled_columns(proto.operator)[0] is None
    for name in ("pg", "lbfgsb", "reference"):
        a, b = _solve(name, proto), _solve(name, problem)
        assert_allclose(a.objective, b.objective, rtol=1e-7)


def test_lipschitz_estimate_matches_the_spectral_norm():
    dense, problem = _make(22)
    _, reduced = coupled_columns(problem.operator)
    estimate = lipschitz_constant(reduced, iterations=200)
    exact = np.linalg.norm(dense, 2) ** 2
    assert exact * (1 - 1e-6) <= estimate * 1.02 and estimate <= exact * (1 + 1e-9)


# ---------------------------------------------------------------------------------------------
# Reference certificate, registry, option errors


def test_reference_reports_a_valid_certificate():
    dense, problem = _make(23)
    x_star, f_star = _lsq_oracle(dense, problem)
    for strategy in ("lsq_linear", "accelerated"):
        result = Reference(strategy=strategy).run(problem)
        info = result.info
        assert info["strategy"] == strategy
        assert info["kkt_residual"] == result.kkt_residual < 1e-7
        assert -1e-12 <= result.objective - f_star <= info["duality_gap"] + 1e-12
        assert np.sum((dense @ (result.x - x_star)) ** 2) <= 2 * info["duality_gap"] + 1e-10
    assert Reference().chosen_strategy(problem) == "lsq_linear"
    assert Reference(exact_limit=10).chosen_strategy(problem) == "accelerated"


def test_every_registered_name_solves():
    _, problem = _make(24)
    names = solvers.available()
    assert set(["sart", "pg", "lbfgsb", "reference"]) <= set(names)
    assert ("jaxopt-pg" in names) == JAXOPT and ("jaxopt-lbfgsb" in names) == JAXOPT
    for name in names:
        result = solvers.solve(problem, method=name, max_iter=5)
        assert result.method == name and result.x.shape == (30, 3)
        _assert_feasible(problem, result.x)


def test_the_core_works_without_jax():
    import subprocess
    import sys

    code = (
        "import sys; sys.modules['jax'] = sys.modules['jaxopt'] = None\n"
        "import numpy as np, scipy.sparse as sp, solvers\n"
        "assert not solvers.JAXOPT_AVAILABLE\n"
        "assert not [n for n in solvers.available() if n.startswith('jaxopt')]\n"
        "P = sp.random_array((30, 20), density=0.4, rng=0, format='csr')\n"
        "problem = solvers.Problem(P, P @ np.full((20, 3), 0.5), None, None)\n"
        "for name in solvers.available():\n"
        "    assert solvers.solve(problem, method=name, max_iter=3).iterations >= 1\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr


def test_option_errors_name_the_option():
    with pytest.raises(OptionError, match="max_iter must be >= 0"):
        ProjectedGradient(max_iter=-1)
    with pytest.raises(OptionError, match="tol must be finite"):
        LBFGSB(tol=float("nan"))
    with pytest.raises(OptionError, match="maxcor must be >= 1"):
        LBFGSB(maxcor=0)
    with pytest.raises(OptionError, match="restart must be one of"):
        ProjectedGradient(restart="sometimes")
    with pytest.raises(OptionError, match="lipschitz must be finite and > 0"):
        ProjectedGradient(lipschitz=0.0)
    with pytest.raises(OptionError, match="strategy must be one of"):
        Reference(strategy="magic")
    with pytest.raises(OptionError, match="invalid options for solver 'lbfgsb'"):
        solvers.solve(_make(0)[1], method="lbfgsb", relaxation=1.0)


# ---------------------------------------------------------------------------------------------
# The jaxopt guard


@pytest.mark.skipif(not JAXOPT, reason="jax / jaxopt not installed")
@pytest.mark.parametrize("name", ["jaxopt-pg", "jaxopt-lbfgsb"])
@pytest.mark.parametrize("mode", ["outside", "nan"])
def test_jaxopt_output_is_guarded(name, mode, monkeypatch):
    from solvers import jaxopt_backend

    _, problem = _make(25)
    original = jaxopt_backend._JaxoptSolver._solver

    class Wild:
        """jaxopt whose iterates leave the box, or turn NaN at the third update."""

        def __init__(self, inner):
            self.inner, self.calls = inner, 0

        def init_state(self, *args):
            return self.inner.init_state(*args)

        def update(self, params, state, *args):
            params, state = self.inner.update(params, state, *args)
            self.calls += 1
            if mode == "outside":
                params = params + 0.5
            elif self.calls >= 3:
                params = params * np.nan
            return params, state

    wild = {}
    monkeypatch.setattr(jaxopt_backend._JaxoptSolver, "_solver",
                        lambda self, n: wild.setdefault(n, Wild(original(self, n))))
    seen = []

    def callback(info):
        _assert_feasible(problem, info["x"])
        seen.append(np.array(info["x"]))

    result = solvers.solve(problem, method=name, max_iter=6, tol=0.0, callback=callback)
    _assert_feasible(problem, result.x)
    if mode == "outside":
        assert result.info["max_bound_violation"] >= 0.4
        assert all(h["bound_violation"] > 0 for h in result.history)
    else:
        assert result.stop_reason == "non_finite"
        assert_array_equal(result.x, seen[-2])  # the last finite iterate


# ---------------------------------------------------------------------------------------------
# The benchmark's 10x class IV check on a small panel (the prototype run is in benchmarks/)


def test_small_panel_benchmark_every_solver_within_0p1_db_of_the_reference(tmp_path):
    from defectfix.bench.accuracy import AccuracyConfig, run_accuracy

    config = AccuracyConfig(panel=(160, 90), images=("astronaut",), densities=("10x IV",),
                            seeds=(0,), max_iter=3000, time_limit_s=30.0,
                            reference_kkt_tol=1e-8, reference_max_iter=20000)
    result = run_accuracy(tmp_path, config)
    rows = {r["solver"]: r for r in result["rows"]}
    reference = rows.pop("reference")
    assert reference["kkt_residual"] < 1e-8 and reference["duality_gap"] >= 0
    assert rows.pop("uncorrected")["psnr_panel_db"] < reference["psnr_panel_db"] - 5
    rows.pop("magnifier")
    assert set(rows) == set(ALL)
    for name, row in rows.items():
        assert abs(row["psnr_gap_db"]) < 0.1, name
        assert row["iterations_to_0p1db"] is not None and row["seconds_to_0p1db"] >= 0, name
    for path in result["paths"].values():
        assert path.stat().st_size > 0
    assert "| 10x IV | pg |" in result["summary"]


def test_benchmark_solver_times_are_on_the_solvers_clock(monkeypatch):
    # Time spent before a run starts (here a 50 ms sleep in front of solvers.solve) is neither
    # solver time nor callback overhead: iteration times stay nonnegative, nondecreasing and
    # within the solver's own wall time.
    import time as time_module
    import types

    import solvers as solvers_module
    from defectfix.bench import accuracy

    P = sp.random_array((60, 40), density=0.2, rng=3, format="csr")
    problem = solvers_module.Problem(P, P @ np.full((40, 3), 0.5), None, None)
    scene = types.SimpleNamespace(problem=problem, x0=np.zeros((40, 3)), start=(1.0, 0.0, 0.0),
                                  retina=lambda residual: residual,
                                  psnr=lambda retina: (time_module.sleep(0.002) or 0.0, 0.0),
                                  ssim=lambda retina: 0.0)
    real_solve = solvers_module.solve

    def slow_start(*args, **kwargs):
        time_module.sleep(0.05)
        return real_solve(*args, **kwargs)

    monkeypatch.setattr(solvers_module, "solve", slow_start)
    result, trace = accuracy._timed_run(scene, "pg", {}, max_iter=8, time_limit_s=30.0,
                                        stop_psnr=None)
    seconds = np.array(trace.seconds)
    assert len(seconds) == 9 and seconds.min() >= 0.0
    assert np.all(np.diff(seconds) >= 0.0)
    assert seconds[-1] <= result.wall_time_s
