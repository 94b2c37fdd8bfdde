"""Projected gradient's diagonal preconditioner and its fused native step, against references.

References: a dense NumPy transcription of FISTA with adaptive (gradient) restart and
per-column steps (the docstring of solvers.ProjectedGradient), NumPy's own float32 arithmetic
for the momentum kernel, float64 NumPy sums, dense eigenvalues for the majorizer, and the same
solver on the scipy backend (the NumPy vector path).
"""

import logging
import math
import pickle

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import solvers
from solvers import Problem, ProjectedGradient, SparseOperator, native
from solvers.base import diagonal_majorizer

needs_native = pytest.mark.skipif(not native.available(), reason="native kernels not built")


def _problem(seed=0, m=90, n=70, channels=3, density=0.08, fixed=0.1):
    rng = np.random.default_rng(seed)
    P = sp.random_array((m, n), density=density, rng=rng, format="csr")
    P = sp.csr_array(P.astype(np.float32).astype(np.float64))  # exact in float32
    target = P @ rng.random((n, channels)) + 0.05 * rng.standard_normal((m, channels))
    mask = rng.random((n, channels)) < fixed
    values = np.where(mask, rng.random((n, channels)), 0.0)
    return P, target, mask, values


def _dense_fista(P, r, mask, values, step, iterations, x0=None):
    """FISTA with gradient restart, per-column steps, clamp to [0, 1] then fix (float64)."""
    A = P.toarray()
    x = np.zeros((A.shape[1], r.shape[1])) if x0 is None else np.array(x0, dtype=np.float64)
    x = np.clip(x, 0, 1)
    x[mask] = values[mask]
    x_prev, t = x.copy(), 1.0
    for _ in range(iterations):
        t_next = 0.5 * (1 + math.sqrt(1 + 4 * t * t))
        y = x + ((t - 1) / t_next) * (x - x_prev)
        x_new = np.clip(y - step * (A.T @ (A @ y - r)), 0, 1)
        x_new[mask] = values[mask]
        if np.vdot(y - x_new, x_new - x) > 0:
            t_next = 1.0
        x_prev, x, t = x, x_new, t_next
    return x


def _dense_pogm(P, r, mask, values, step, iterations, x0=None):
    """POGM (Kim & Fessler 2018, eqs. of their Algorithm with restart) with per-column steps
    as the metric, gradient restart, clamp to [0, 1] then fix (float64, dense)."""
    A = P.toarray()
    x = np.zeros((A.shape[1], r.shape[1])) if x0 is None else np.array(x0, dtype=np.float64)
    x = np.clip(x, 0, 1)
    x[mask] = values[mask]
    u_prev, z_prev, y_prev, zeta_prev, t = x.copy(), x.copy(), x.copy(), step.copy(), 1.0
    for _ in range(iterations):
        gradient = A.T @ (A @ x - r)
        u = x - step * gradient
        t_next = 0.5 * (1 + math.sqrt(1 + 4 * t * t))
        beta, gamma = (t - 1) / t_next, t / t_next
        with np.errstate(divide="ignore", invalid="ignore"):
            z = (u + beta * (u - u_prev) + gamma * (u - x)
                 - beta * np.where(zeta_prev > 0, step / zeta_prev, 0) * (x - z_prev))
        zeta = step * (1 + beta + gamma)
        x_new = np.clip(z, 0, 1)
        x_new[mask] = values[mask]
        with np.errstate(divide="ignore", invalid="ignore"):
            composite = gradient - np.where(zeta > 0, (x_new - z) / zeta, 0)  # F'(x)
        y = x - step * composite
        if np.vdot(-composite, y - y_prev) <= 0:
            t_next = 1.0
        u_prev, z_prev, y_prev, zeta_prev, x, t = u, z, y, zeta, x_new, t_next
    return x


_DENSE = {"pogm": _dense_pogm, "fista": _dense_fista}


# ------------------------------------------------------------------------------ the majorizer


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(m=st.integers(1, 30), n=st.integers(1, 30), density=st.floats(0.05, 1.0),
       seed=st.integers(0, 2**16))
def test_diagonal_majorizer_bounds_PtP_for_nonnegative_P(m, n, density, seed):
    P = sp.random_array((m, n), density=density, rng=seed, format="csr")
    d = diagonal_majorizer(solvers.aslinearoperator(P))
    A = P.toarray()
    np.testing.assert_allclose(d.ravel(), A.T @ A.sum(axis=1), rtol=1e-12, atol=1e-12)
    gap = np.linalg.eigvalsh(np.diag(d.ravel()) - A.T @ A)  # D - P^T P is positive semidefinite
    assert gap.min() >= -1e-9 * max(1.0, d.max())


def test_no_majorizer_for_a_P_with_negative_entries_and_the_scalar_step_is_used(caplog):
    P, target, mask, values = _problem(1)
    P = P.copy()
    P.data[0] = -P.data[0]
    op = SparseOperator(P, backend="scipy")
    assert diagonal_majorizer(op) is None
    with caplog.at_level(logging.INFO, logger="solvers.projected_gradient"):
        result = solvers.solve(Problem(op, target, mask, values), "pg", max_iter=5, tol=0.0)
        solvers.solve(Problem(op, target, mask, values), "pg", max_iter=5, tol=0.0)
    assert result.info["preconditioner"] is None and result.info["step"] > 0
    assert caplog.text.count("not known to be nonnegative") <= 1


# ------------------------------------------------------------------------------ the solver


@pytest.mark.parametrize("momentum", ["pogm", "fista"])
@pytest.mark.parametrize("backend", ["scipy", "native"])
def test_pg_with_the_diagonal_step_matches_a_dense_transcription(backend, momentum):
    if backend == "native" and not native.available():
        pytest.skip("native kernels not built")
    P, target, mask, values = _problem(2)
    op = SparseOperator(P, backend=backend)
    result = solvers.solve(Problem(op, target, mask, values), "pg", max_iter=40, tol=0.0,
                           momentum=momentum)
    assert result.info["momentum"] == momentum
    assert result.info["preconditioner"] == "diagonal"
    assert (result.state.plan is not None) == (backend == "native")
    A = P.toarray()
    d = A.T @ A.sum(axis=1)
    step = np.where(d > 0, 1.0 / np.where(d > 0, d, 1.0), 0.0)[:, None]
    reference = _DENSE[momentum](P, target, mask, values, step, 40)
    np.testing.assert_allclose(result.x, reference, atol=2e-5)


def _light_field_like_problem():
    """An operator whose columns differ in weight by a factor 20, as a light field's do, and
    the objective at its optimum."""
    P, target, mask, values = _problem(3, m=200, n=120, density=0.05, fixed=0.0)
    P = sp.csr_array(P @ sp.diags_array(np.linspace(0.2, 4.0, P.shape[1])))
    problem = Problem(SparseOperator(P, backend="scipy", dtype=np.float64), target, mask, values)
    return problem, solvers.solve(problem, "pg", max_iter=3000, tol=0.0, dtype=np.float64).objective


def _iterations_to_the_optimum(problem, best, every, **options):
    """The first multiple of ``every`` iterations of float64 pg within 1e-4 of ``best``."""
    for k in range(every, 3000, every):
        r = solvers.solve(problem, "pg", max_iter=k, tol=0.0, dtype=np.float64, **options)
        if r.objective <= best * (1 + 1e-4) + 1e-12:
            return k
    return 3000


def test_pogm_needs_fewer_iterations_than_fista():
    # the worst-case bound of POGM is about half FISTA's
    problem, best = _light_field_like_problem()
    assert (_iterations_to_the_optimum(problem, best, 5, momentum="pogm")
            < _iterations_to_the_optimum(problem, best, 5, momentum="fista"))


def test_the_diagonal_step_needs_fewer_iterations_than_1_over_L():
    problem, best = _light_field_like_problem()
    assert (_iterations_to_the_optimum(problem, best, 10, preconditioner="diagonal")
            < _iterations_to_the_optimum(problem, best, 10, preconditioner=None))


@needs_native
@pytest.mark.parametrize("momentum", ["pogm", "fista"])
@pytest.mark.parametrize("channels", [1, 2, 3, 4])
@pytest.mark.parametrize("preconditioner", ["diagonal", None])
def test_fused_step_equals_the_numpy_path(channels, preconditioner, momentum, isa, nthreads):
    P, target, mask, values = _problem(4, channels=channels)
    runs = {}
    for backend in ("native", "scipy"):
        problem = Problem(SparseOperator(P, backend=backend), target, mask, values)
        runs[backend] = solvers.solve(problem, "pg", max_iter=30, tol=0.0,
                                      preconditioner=preconditioner, momentum=momentum)
    fused, plain = runs["native"], runs["scipy"]
    assert fused.state.plan is not None and plain.state.plan is None
    np.testing.assert_allclose(fused.x, plain.x, atol=2e-5)
    objectives = [h["objective"] for h in fused.history]
    np.testing.assert_allclose(objectives, [h["objective"] for h in plain.history], rtol=1e-4)
    assert fused.info["restarts"] == plain.info["restarts"]


@needs_native
@pytest.mark.parametrize("momentum", ["pogm", "fista"])
@pytest.mark.parametrize("channels", [3, 4])
def test_fused_step_equals_the_numpy_path_with_bounds_per_entry(channels, momentum, isa):
    # per-entry bounds reach the kernels as padded arrays (the vector path of POGM loads them)
    P, target, mask, values = _problem(20, channels=channels)
    rng = np.random.default_rng(21)
    lower = rng.uniform(0.0, 0.3, (P.shape[1], channels))
    upper = lower + rng.uniform(0.2, 0.6, (P.shape[1], channels))
    values = np.clip(values, lower, upper)
    runs = {}
    for backend in ("native", "scipy"):
        problem = Problem(SparseOperator(P, backend=backend), target, mask, values, lower=lower, upper=upper)
        runs[backend] = solvers.solve(problem, "pg", max_iter=30, tol=0.0, momentum=momentum)
    fused, plain = runs["native"], runs["scipy"]
    assert fused.state.plan is not None and plain.state.plan is None
    np.testing.assert_allclose(fused.x, plain.x, atol=2e-5)
    free = ~mask
    assert np.all(fused.x[free] >= lower[free].astype(np.float32)) and np.all(fused.x[free] <= upper[free].astype(np.float32))
    np.testing.assert_array_equal(fused.x[mask], values[mask].astype(np.float32))


@needs_native
@pytest.mark.parametrize("momentum", ["pogm", "fista"])
@pytest.mark.parametrize("restart", ["function", None])
def test_fused_step_equals_the_numpy_path_for_every_restart_rule(restart, momentum, isa):
    # 60 iterations: near convergence float32 rounding can move a function restart by one
    # iteration
    P, target, mask, values = _problem(16, m=400, n=300)
    runs = {}
    for backend in ("native", "scipy"):
        problem = Problem(SparseOperator(P, backend=backend), target, mask, values)
        runs[backend] = solvers.solve(problem, "pg", max_iter=60, tol=0.0, restart=restart,
                                      momentum=momentum)
    fused, plain = runs["native"], runs["scipy"]
    assert fused.state.plan is not None and plain.state.plan is None
    np.testing.assert_allclose(fused.x, plain.x, atol=2e-5)
    np.testing.assert_allclose([h["objective"] for h in fused.history],
                               [h["objective"] for h in plain.history], rtol=1e-4)
    assert fused.info["restarts"] == plain.info["restarts"]
    if restart is None:
        assert fused.info["restarts"] == 0


@needs_native
def test_fused_results_are_bit_identical_across_thread_counts():
    P, target, mask, values = _problem(5, m=3000, n=2500, density=0.01)
    out = []
    before = native.threads()
    try:
        for threads in (1, 2, 3):
            native.set_threads(threads)
            problem = Problem(SparseOperator(P, backend="native"), target, mask, values)
            out.append(solvers.solve(problem, "pg", max_iter=15, tol=0.0).x)
    finally:
        native.set_threads(before)
    assert all(np.array_equal(out[0], o) for o in out[1:])


@needs_native
def test_warm_starts_continue_exactly_and_results_do_not_share_the_plan():
    P, target, mask, values = _problem(6)
    problem = Problem(SparseOperator(P, backend="native"), target, mask, values)
    whole = solvers.solve(problem, "pg", max_iter=20, tol=0.0)
    half = solvers.solve(problem, "pg", max_iter=10, tol=0.0)
    x_half = half.state.x.copy()
    first = solvers.solve(problem, "pg", x0=half, max_iter=10, tol=0.0)
    again = solvers.solve(problem, "pg", x0=half, max_iter=10, tol=0.0)  # the plan moved on
    np.testing.assert_array_equal(first.x, whole.x)
    np.testing.assert_array_equal(again.x, whole.x)
    np.testing.assert_array_equal(half.state.x, x_half)  # its state owns its iterate
    assert not np.may_share_memory(half.state.x, half.state.plan._x)
    restored = pickle.loads(pickle.dumps(half.state))  # continues on NumPy
    assert restored.plan is None and restored.residual is not None


@needs_native
@pytest.mark.parametrize("method", ["pg", "sart"])
def test_states_handed_to_a_callback_keep_their_iterates(method):
    P, target, mask, values = _problem(7)
    problem = Problem(SparseOperator(P, backend="native"), target, mask, values)
    kept = []
    solvers.solve(problem, method, max_iter=6, tol=0.0,
                  callback=lambda info: kept.append((info["state"], info["state"].x.copy())))
    assert len(kept) == 6
    for state, x in kept:
        np.testing.assert_array_equal(state.x, x)
    assert not np.array_equal(kept[0][1], kept[-1][1])


# ------------------------------------------------------------------------------ the C vector kernels


@needs_native
def test_one_step_takes_the_momentum_and_sums_inside_the_column_pass(isa, nthreads):
    # large enough for several blocks and the 2-thread path; dense NumPy transcription
    P, target, mask, values = _problem(14, m=2600, n=1800, density=0.03)
    _, plan = _pg_plan(P, target, mask, values)
    rng = np.random.default_rng(15)
    x = np.clip(rng.random((P.shape[1], 3)), 0.05, 0.95).astype(np.float32)
    x[mask] = values[mask]
    x_prev = np.clip(x + 0.05 * rng.standard_normal(x.shape), 0, 1).astype(np.float32)
    x_prev[mask] = values[mask]
    beta = np.float32(0.6)
    plan.start(x, x_prev)
    plan.step(float(beta))
    A = P.toarray()
    delta = beta * (x - x_prev)  # float32, as the kernel
    y = x + delta
    residual_y = A @ y.astype(np.float64) - target
    step = plan._step.astype(np.float64)[:, None]
    expected = np.clip(y - step * (A.T @ residual_y), 0, 1)
    expected[mask] = values[mask]
    np.testing.assert_allclose(plan.get_x(), expected, atol=2e-5)
    np.testing.assert_array_equal(plan.view_x_prev(), x)  # x_prev <- x_k in the same pass
    # g_prev <- the gradient at x_k, in the same pass
    np.testing.assert_allclose(plan._g_prev[:, :3], A.T @ (A @ x.astype(np.float64) - target), atol=2e-4)
    moved = plan.get_x().astype(np.float64) - x
    assert plan.sums[0] == pytest.approx(np.sum(moved**2), rel=1e-9)
    assert plan.sums[1] == pytest.approx(np.sum(x.astype(np.float64) ** 2), rel=1e-9)
    dot = np.sum(delta.astype(np.float64) * moved)
    assert plan.restart_dot == pytest.approx(dot - np.sum(moved**2), rel=1e-6, abs=1e-9)


@pytest.mark.parametrize("method", ["sart", "pg", "lbfgsb"])
def test_callback_info_computes_x_and_residual_only_when_read(method, monkeypatch):
    from solvers.base import IterateState

    P, target, mask, values = _problem(8)
    problem = Problem(P, target, mask, values)
    calls = {"full_x": 0}
    full_x = IterateState.full_x

    def counting_full_x(self):
        calls["full_x"] += 1
        return full_x(self)

    monkeypatch.setattr(IterateState, "full_x", counting_full_x)
    counted = []
    solvers.solve(problem, method, max_iter=4, tol=0.0, callback=lambda info: counted.append(len(info)))
    assert calls["full_x"] == 1  # only the result's
    kept = []
    plain = solvers.solve(problem, method, max_iter=4, tol=0.0, callback=kept.append)
    final = kept[-1]
    assert {"iteration", "objective", "change", "x", "residual", "state"} <= set(final)
    assert len(final) == counted[-1] == len(dict(final))
    np.testing.assert_array_equal(final["x"], plain.x)  # read after the run: still its iterate
    A = P.toarray()
    np.testing.assert_allclose(final["residual"], A @ np.asarray(final["x"], np.float64) - target,
                               atol=1e-4)
    assert not final["x"].flags.writeable and not final["residual"].flags.writeable
    with pytest.raises(KeyError):
        final["nothing"]


@needs_native
def test_a_sart_plan_without_row_weights_steps_as_with_unit_weights(isa, nthreads):
    P, target, mask, values = _problem(9)
    op = native.NativeCSR(P)
    step = np.full(P.shape[1], 0.05, np.float32)
    plans = [op.sart(target, row_weights=w, step=step, fixed_mask=mask, fixed_values=values)
             for w in (None, np.ones(P.shape[0], np.float32))]
    for plan in plans:
        plan.start(np.full((P.shape[1], 3), 0.5, np.float32))
        plan.run(5)
    np.testing.assert_array_equal(plans[0].get_x(), plans[1].get_x())
    assert plans[0].objective == plans[1].objective


# ------------------------------------------------------------------------------ the momentum in the column pass


def _majorizer_steps(P) -> np.ndarray:
    return (1.0 / np.maximum(diagonal_majorizer(solvers.aslinearoperator(P)).ravel(), 1e-12)).astype(np.float32)


def _pg_plan(P, target, mask, values):
    op = native.NativeCSR(P)
    return op.matrix, ProjectedGradientPlan(op, target, step=_majorizer_steps(P), fixed_mask=mask,
                                            fixed_values=values)


ProjectedGradientPlan = native.ProjectedGradientPlan
_BETAS = [0.0, 0.3, 0.5, 0.0, 0.7, 0.1, 0.9, 0.0, 0.45]  # zeros: restarts


@needs_native
@pytest.mark.parametrize("channels", [1, 3, 4])
def test_steps_with_momentum_follow_a_dense_float64_transcription(isa, nthreads, channels):
    # large enough for several row blocks and for the 2-thread path (>= 65536 entries); the
    # reference extrapolates the point and takes the gradient there (no gradient momentum)
    P, target, mask, values = _problem(10, m=2600, n=1800, channels=channels, density=0.03)
    assert P.nnz >= 65536
    _, plan = _pg_plan(P, target, mask, values)
    A = P.toarray()
    step = plan._step.astype(np.float64)[:, None]
    x = x_prev = np.full((P.shape[1], channels), 0.5)
    plan.start(x.astype(np.float32))
    for beta in _BETAS:
        y = x + beta * (x - x_prev)
        x_new = np.clip(y - step * (A.T @ (A @ y - target)), 0, 1)
        x_new[mask] = values[mask]
        objective, _ = plan.step(beta)
        x_prev, x = x, x_new
        np.testing.assert_allclose(plan.get_x(), x, atol=1e-4)
        assert objective == pytest.approx(0.5 * np.sum((A @ x - target) ** 2), rel=1e-4, abs=1e-6)
    np.testing.assert_allclose(plan.view_residual(), A @ plan.get_x().astype(np.float64) - target, atol=1e-4)


@needs_native
def test_a_plan_started_from_an_iterate_and_its_predecessor_continues_bit_identically(isa, nthreads):
    P, target, mask, values = _problem(12, m=2600, n=1800, density=0.03)
    start = np.full((P.shape[1], 3), 0.5, np.float32)
    _, whole = _pg_plan(P, target, mask, values)
    whole.start(start)
    seen = [whole.step(beta) + (whole.restart_dot,) + whole.sums for beta in _BETAS]
    _, first = _pg_plan(P, target, mask, values)
    first.start(start)
    head = [first.step(beta) + (first.restart_dot,) + first.sums for beta in _BETAS[:4]]
    _, then = _pg_plan(P, target, mask, values)
    then.start(first.get_x(), np.array(first.view_x_prev()))  # x_prev's gradient from P^T
    tail = [then.step(beta) + (then.restart_dot,) + then.sums for beta in _BETAS[4:]]
    assert head + tail == seen
    np.testing.assert_array_equal(then.get_x(), whole.get_x())
    np.testing.assert_array_equal(then.view_residual(), whole.view_residual())


@needs_native
def test_right_after_a_start_the_momentum_is_a_no_op():
    # x_prev = x after start(x): y = x whatever beta is (and the gradient before is not needed)
    P, target, mask, values = _problem(11)
    plans = [_pg_plan(P, target, mask, values)[1] for _ in range(2)]
    for plan, beta in zip(plans, (0.0, 0.8)):
        plan.start(np.full((P.shape[1], 3), 0.5, np.float32))
        plan.step(beta)
        plan.step(0.3)
    np.testing.assert_array_equal(plans[0].get_x(), plans[1].get_x())
    assert plans[0].objective == plans[1].objective


def _pogm_plan(P, target, mask, values):
    return native.OptimizedGradientPlan(native.NativeCSR(P), target, step=_majorizer_steps(P),
                                        fixed_mask=mask, fixed_values=values)


@needs_native
def test_a_pogm_step_follows_the_equations_inside_the_column_pass(isa, nthreads):
    # several blocks and the 2-thread path; dense float64 transcription of one step from a
    # given history (u_prev, z_prev, c_prev) with given coefficients
    P, target, mask, values = _problem(17, m=2600, n=1800, density=0.03)
    plan = _pogm_plan(P, target, mask, values)
    rng = np.random.default_rng(18)
    x = np.clip(rng.random((P.shape[1], 3)), 0.05, 0.95).astype(np.float32)
    x[mask] = values[mask]
    u_prev = (x + 0.05 * rng.standard_normal(x.shape)).astype(np.float32)
    z_prev = (x + 0.05 * rng.standard_normal(x.shape)).astype(np.float32)
    beta, gamma, c_prev, c = 0.4, 0.7, 1.9, 2.1
    plan.start(x, u_prev, z_prev)
    plan.step(beta, gamma, c_prev, c)
    A = P.toarray()
    s = plan._step.astype(np.float64)[:, None]
    x64 = x.astype(np.float64)
    u = x64 - s * (A.T @ (A @ x64 - target))
    z = u + beta * (u - u_prev) + gamma * (u - x64) - (beta / c_prev) * (x64 - z_prev)
    expected = np.clip(z, 0, 1)
    expected[mask] = values[mask]
    np.testing.assert_allclose(plan.get_x(), expected, atol=2e-5)
    np.testing.assert_allclose(plan.view_u_prev(), u, atol=2e-5)
    np.testing.assert_allclose(plan.view_z_prev(), z, atol=2e-5)
    y, y_prev = u + (expected - z) / c, u_prev + (x64 - z_prev) / c_prev
    dot = np.sum(((y - x64) * (y - y_prev)).sum(axis=1) / s.ravel())
    assert plan.restart_dot == pytest.approx(dot, rel=1e-4, abs=1e-7)
    moved = plan.get_x().astype(np.float64) - x64
    assert plan.sums[0] == pytest.approx(np.sum(moved**2), rel=1e-9)
    assert plan.sums[1] == pytest.approx(np.sum(x64**2), rel=1e-9)
    np.testing.assert_allclose(plan.view_residual(), A @ plan.get_x().astype(np.float64) - target, atol=2e-5)


@needs_native
def test_a_pogm_plan_started_from_its_history_continues_bit_identically(isa, nthreads):
    P, target, mask, values = _problem(19, m=2600, n=1800, density=0.03)
    start = np.full((P.shape[1], 3), 0.5, np.float32)
    coefficients = [(0.0, 0.62, 1.0, 1.62), (0.28, 0.78, 1.62, 2.06), (0.43, 0.84, 2.06, 2.27),
                    (0.0, 0.62, 2.27, 1.62), (0.28, 0.78, 1.62, 2.06), (0.43, 0.84, 2.06, 2.27)]
    whole = _pogm_plan(P, target, mask, values)
    whole.start(start)
    seen = [whole.step(*k) + (whole.restart_dot,) + whole.sums for k in coefficients]
    first = _pogm_plan(P, target, mask, values)
    first.start(start)
    head = [first.step(*k) + (first.restart_dot,) + first.sums for k in coefficients[:3]]
    then = _pogm_plan(P, target, mask, values)
    then.start(first.get_x(), np.array(first.view_u_prev()), np.array(first.view_z_prev()))
    tail = [then.step(*k) + (then.restart_dot,) + then.sums for k in coefficients[3:]]
    assert head + tail == seen
    np.testing.assert_array_equal(then.get_x(), whole.get_x())
    with pytest.raises(solvers.OperatorError, match="c_prev, c > 0"):
        then.step(0.1, 0.5, 0.0, 1.6)


@needs_native
def test_the_plan_residual_and_gradient_match_dense_products():
    P, target, mask, values = _problem(12)
    matrix, plan = _pg_plan(P, target, mask, values)
    plan.start(np.full((P.shape[1], 3), 0.5, np.float32))
    for beta in (0.0, 0.6, 0.6):
        plan.step(beta)
    A = P.toarray()
    x = plan.get_x().astype(np.float64)
    residual = A @ x - target
    np.testing.assert_allclose(plan.view_residual(), residual, atol=2e-5)
    np.testing.assert_allclose(plan.gradient(), A.T @ residual, atol=2e-4)
    assert plan.objective == pytest.approx(0.5 * np.sum(residual**2), rel=1e-5)


@needs_native
def test_a_pg_run_evaluates_its_result_from_the_plan_as_the_problem_does():
    P, target, mask, values = _problem(13, m=400, n=300)
    problem = Problem(P, target, mask, values)
    result = solvers.solve(problem, "pg", max_iter=25, tol=0.0)
    objective, kkt = problem.evaluate(result.x.astype(np.float32))
    assert result.objective == pytest.approx(objective, rel=1e-6)
    assert result.kkt_residual == pytest.approx(kkt, rel=1e-3, abs=1e-6)
    exact_objective, exact_kkt = problem.objective(result.x), problem.kkt_residual(result.x)
    assert result.objective == pytest.approx(exact_objective, rel=1e-5)
    assert result.kkt_residual == pytest.approx(exact_kkt, rel=1e-2, abs=1e-5)


# ------------------------------------------------------------------------------ edge cases of the review


@needs_native
def test_an_initial_pogm_state_continues_on_numpy_after_pickling():
    import pickle

    P, target, mask, values = _problem(6)
    problem = Problem(SparseOperator(P, backend="native"), target, mask, values)
    solver = solvers.ProjectedGradient(tol=0.0)
    fused = solver.init_state(problem)
    assert fused.plan is not None
    state = pickle.loads(pickle.dumps(fused))
    x = state.x
    for _ in range(5):  # on NumPy now: the plan stays in the pickling process
        x, state = solver.update(x, state, problem)
    x_fused, fused_state = fused.x, fused
    for _ in range(5):
        x_fused, fused_state = solver.update(x_fused, fused_state, problem)
    np.testing.assert_allclose(x, x_fused, atol=2e-5)


@needs_native
@pytest.mark.parametrize("momentum", ["pogm", "fista"])
def test_a_function_restart_after_a_jump_compares_with_the_new_points_objective(momentum):
    # update(other_x, state) restarts the momentum at other_x; the function restart's test then
    # compares the step's objective with other_x's, on both paths
    P, target, mask, values = _problem(7)
    restarts = {}
    for backend in ("native", "scipy"):
        problem = Problem(SparseOperator(P, backend=backend), target, mask, values)
        solver = solvers.ProjectedGradient(tol=0.0, restart="function", momentum=momentum)
        x, state = solver.init_state(problem).x, solver.init_state(problem)
        for _ in range(3):
            x, state = solver.update(x, state, problem)
        x, state = solver.update(np.ones_like(x), state, problem)
        restarts[backend] = state.restarts
    assert restarts["native"] == restarts["scipy"] == 0


@pytest.mark.parametrize("momentum", ["pogm", "fista"])
def test_a_column_too_weak_for_a_float32_step_stays_where_it_starts(momentum):
    # D = 1e-40: 1 / D overflows float32; the column is numerically empty and keeps its start
    P = sp.csr_array(sp.block_diag([sp.csr_array([[1e-20]]), sp.random_array((20, 15), density=0.3, rng=8)]))
    target = np.ones((P.shape[0], 3))
    problem = Problem(SparseOperator(P, backend="scipy"), target, None, None)
    result = solvers.solve(problem, "pg", max_iter=20, tol=0.0, momentum=momentum)
    assert np.all(np.isfinite(result.x))
    np.testing.assert_array_equal(result.x[0], 0.0)  # the projected default start


@needs_native
def test_the_column_pass_refuses_padded_buffers_too_short_for_whole_rows():
    # POGM's vector path reads and writes 4 floats of every padded row, the last one included
    from solvers._native import _kernels

    P, target, mask, values = _problem(9)
    plan = _pogm_plan(P, target, None, None)
    plan.start(np.full((P.shape[1], 3), 0.5, np.float32))
    n = P.shape[1]
    short = np.zeros((n - 1) * 4 + 3, np.float32)  # enough for 3 lanes of the last row only
    args = list(plan._col_args)
    args[8] = short  # x
    with pytest.raises(ValueError, match="x holds"):
        _kernels.colpass(*args, plan._u_prev, plan._z_prev, 0.3, 2, 0.5, 0.5, 0.5)
    with pytest.raises(ValueError, match="momentum buffer a holds"):
        _kernels.colpass(*plan._col_args, short, plan._z_prev, 0.3, 2, 0.5, 0.5, 0.5)
