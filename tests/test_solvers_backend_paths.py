"""Every product backend path gives the same SART, projected-gradient and L-BFGS-B results.

Paths: the native kernels on the baseline instruction set and on AVX2 (where the CPU has it),
torch (where installed) and scipy. Oracles, independent of the code under test: a dense float64
NumPy transcription of eq. S.5 / S.6 with clamping and fixing (SART) and of plain projected
gradient with a given step, and scipy's ``lsq_linear`` (the exact bounded least-squares optimum)
for L-BFGS-B. float32 paths must agree with them to 1e-5 (relative to the scale of the values).
Problems: random P with empty rows and columns, and a real P of the prototype's optics, both
with fixed pixels.
"""

from __future__ import annotations

import logging

import numpy as np
import pytest
import scipy.optimize
import scipy.sparse as sp

import solvers
import solvers.backends as backends
import solvers.base as base_module
from solvers import LBFGSB, SART, Problem, ProjectedGradient, SparseOperator, native


def _paths():
    out = []
    if native.available():
        out += [("native", isa) for isa in native.isas()]
    if backends.torch_available():
        out.append(("torch", None))
    out.append(("scipy", None))
    return out


PATHS = _paths()


@pytest.fixture(params=PATHS, ids=[f"{b}-{i}" if i else b for b, i in PATHS])
def path(request):
    backend, isa = request.param
    if isa is not None:
        before = native.isa()
        native.set_isa(isa)
        yield backend
        native.set_isa(before)
    else:
        yield backend


def _random_problem(seed=0, m=260, n=180, channels=3):
    """Nonnegative P with empty rows and columns; fixed pixels; target from a feasible panel."""
    rng = np.random.default_rng(seed)
    dense = rng.uniform(size=(m, n)) * (rng.uniform(size=(m, n)) < 0.06)
    dense[[0, 17, m - 1], :] = 0.0
    dense[:, [0, 5, 90, n - 1]] = 0.0
    P = sp.csr_array(dense)
    truth = rng.uniform(size=(n, channels))
    mask = rng.uniform(size=(n, channels)) < 0.08
    values = np.where(rng.uniform(size=(n, channels)) < 0.5, 0.0, 1.0)
    target = P @ truth + 0.01 * rng.standard_normal((m, channels))
    return P, target, mask, values


@pytest.fixture(scope="module")
def real_problem(small_geometry):
    from defectfix.projection import build_projection

    P = sp.csr_array(build_projection(small_geometry, retina_oversample=1.0, cache=False).matrix)
    rng = np.random.default_rng(3)
    n = P.shape[1]
    truth = rng.uniform(size=(n, 3))
    mask = rng.uniform(size=(n, 3)) < 0.01
    values = np.where(rng.uniform(size=(n, 3)) < 0.5, 0.0, 1.0)
    return P, P @ truth, mask, values


def _on(backend, P, target, mask, values):
    return Problem(SparseOperator(P, backend=backend), target, mask, values)


def _rounded(P):
    """P as the float32 solvers store it, in float64."""
    return sp.csr_array(P, dtype=np.float32).astype(np.float64).toarray()


def _dense_sart(P, target, mask, values, iterations):
    """Eq. S.5 / S.6 in float64 on a dense P: clamp to [0, 1], then fix; from the projected 0."""
    A = _rounded(P)
    rows, cols = A.sum(axis=1), A.sum(axis=0)
    w = np.divide(1.0, rows, out=np.zeros_like(rows), where=rows > 0)[:, None]
    v = np.divide(1.0, cols, out=np.zeros_like(cols), where=cols > 0)[:, None]
    x = np.where(mask, values, 0.0)
    for _ in range(iterations):
        x = x - v * (A.T @ (w * (A @ x - target)))
        x = np.where(mask, values, np.clip(x, 0.0, 1.0))
    return x


def _dense_projected_gradient(P, target, mask, values, step, iterations):
    A = _rounded(P)
    x = np.where(mask, values, 0.0)
    for _ in range(iterations):
        x = x - step * (A.T @ (A @ x - target))
        x = np.where(mask, values, np.clip(x, 0.0, 1.0))
    return x


def _assert_f32_close(got, expected):
    scale = max(1.0, float(np.abs(expected).max()))
    err = float(np.abs(np.asarray(got, np.float64) - expected).max())
    assert err <= 1e-5 * scale, err


def test_sart_on_every_path_equals_the_dense_transcription(path):
    P, target, mask, values = _random_problem(0)
    result = solvers.solve(_on(path, P, target, mask, values), "sart", max_iter=40, tol=0.0)
    assert result.iterations == 40
    _assert_f32_close(result.x, _dense_sart(P, target, mask, values, 40))
    fused = result.state.plan is not None
    assert fused == (path == "native")  # the fused native step runs exactly on 'native'
    assert np.array_equal(result.x[mask], values[mask].astype(np.float32))


def test_sart_on_every_path_on_a_real_P(path, real_problem):
    P, target, mask, values = real_problem
    result = solvers.solve(_on(path, P, target, mask, values), "sart", max_iter=15, tol=0.0)
    _assert_f32_close(result.x, _dense_sart(P, target, mask, values, 15))


def test_sart_history_and_callback_on_every_path(path):
    # objective and change recorded per iteration, and the callback's residual, equal the
    # oracle's for the iterate they describe
    P, target, mask, values = _random_problem(1)
    A = _rounded(P)
    seen = []
    problem = _on(path, P, target, mask, values)
    result = solvers.solve(problem, "sart", max_iter=5, tol=0.0,
                           callback=lambda info: seen.append((info["x"].copy(),
                                                              info["residual"].copy())))
    previous = np.where(mask, values, 0.0)
    for k, (entry, (x, residual)) in enumerate(zip(result.history, seen), start=1):
        expected = _dense_sart(P, target, mask, values, k)
        _assert_f32_close(x, expected)
        _assert_f32_close(residual, A @ expected - target)
        objective = 0.5 * np.sum((A @ expected - target) ** 2)
        assert entry["objective"] == pytest.approx(objective, rel=1e-5)
        change = np.linalg.norm(expected - previous) / np.linalg.norm(previous)
        assert entry["change"] == pytest.approx(change, rel=1e-4)
        previous = expected


def test_sart_warm_starts_on_every_path(path):
    P, target, mask, values = _random_problem(2)
    problem = _on(path, P, target, mask, values)
    first = solvers.solve(problem, "sart", max_iter=7, tol=0.0)
    again = solvers.solve(problem, "sart", x0=first, max_iter=6, tol=0.0)
    twice = solvers.solve(problem, "sart", x0=first, max_iter=6, tol=0.0)  # the same result again
    whole = solvers.solve(problem, "sart", max_iter=13, tol=0.0)
    np.testing.assert_array_equal(again.x, twice.x)
    np.testing.assert_array_equal(again.x, whole.x)
    from_array = solvers.solve(problem, "sart", x0=first.x, max_iter=6, tol=0.0)
    _assert_f32_close(from_array.x, whole.x.astype(np.float64))


def test_sart_free_weights_and_bounds_arrays_on_every_path(path):
    P, target, mask, values = _random_problem(4, channels=2)
    values = np.where(values > 0.5, 0.8, 0.1)  # inside the bounds below
    n = P.shape[1]
    upper = np.full((n, 2), 0.8)
    ref = solvers.solve(Problem(SparseOperator(P, backend="scipy", dtype=np.float64), target,
                                mask, values, lower=0.1, upper=upper),
                        "sart", max_iter=25, tol=0.0, weights="free", dtype=np.float64)
    got = solvers.solve(Problem(SparseOperator(P, backend=path), target, mask, values,
                                lower=0.1, upper=upper),
                        "sart", max_iter=25, tol=0.0, weights="free")
    _assert_f32_close(got.x, ref.x)


def test_projected_gradient_on_every_path(path, real_problem):
    P, target, mask, values = _random_problem(5)
    L = float(np.linalg.norm(_rounded(P), 2) ** 2)
    plain = solvers.solve(_on(path, P, target, mask, values), "pg", max_iter=30, tol=0.0,
                          acceleration=False, lipschitz=L)
    _assert_f32_close(plain.x, _dense_projected_gradient(P, target, mask, values, 1 / L, 30))
    # accelerated, with the power-iteration step: the same iterates as float64 on scipy
    for P_, target_, mask_, values_ in ((P, target, mask, values), real_problem):
        ref = solvers.solve(Problem(SparseOperator(P_, backend="scipy", dtype=np.float64),
                                    target_, mask_, values_),
                            "pg", max_iter=20, tol=0.0, dtype=np.float64)
        got = solvers.solve(_on(path, P_, target_, mask_, values_), "pg", max_iter=20, tol=0.0)
        _assert_f32_close(got.x, ref.x)


def _exact_optimum(P, target, mask, values):
    """Per channel: the free entries of the bounded least-squares problem, by lsq_linear."""
    A = _rounded(P)
    x = np.where(mask, values, 0.0)
    for c in range(target.shape[1]):
        free = ~mask[:, c]
        rhs = target[:, c] - A[:, ~free] @ values[~free, c]
        x[free, c] = scipy.optimize.lsq_linear(A[:, free], rhs, bounds=(0.0, 1.0),
                                               tol=1e-14).x
    return x


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_lbfgsb_on_every_path_reaches_the_exact_optimum(path, dtype):
    P, target, mask, values = _random_problem(6, m=300, n=120)
    result = solvers.solve(_on(path, P, target, mask, values), "lbfgsb", max_iter=400,
                           tol=1e-12, dtype=dtype)
    optimum = _exact_optimum(P, target, mask, values)
    columns = np.flatnonzero(_rounded(P).any(axis=0))  # an unreached column keeps its start
    A = _rounded(P)
    best = 0.5 * np.sum((A @ optimum - target) ** 2)
    reached = 0.5 * np.sum((A @ np.asarray(result.x, np.float64) - target) ** 2)
    assert best <= reached <= best * (1 + 1e-5)
    if dtype == np.float64:
        _assert_f32_close(result.x[columns], optimum[columns])
    else:  # float32 gradients: the optimum's objective, the iterate to float32 conditioning
        assert np.abs(result.x[columns] - optimum[columns]).max() < 1e-3


def test_fused_step_falls_back_for_float64_and_many_channels_with_one_log_line(caplog,
                                                                             monkeypatch):
    if not native.available():
        pytest.skip("native kernels not built")
    monkeypatch.setattr(base_module, "_SAID_ONCE", set())
    P, target, mask, values = _random_problem(7, channels=6)
    with caplog.at_level(logging.INFO, logger="solvers.base"):
        for _ in range(2):
            wide = solvers.solve(_on("native", P, target, mask, values), "sart", max_iter=10,
                                 tol=0.0)
            assert wide.state.plan is None
        float64 = solvers.solve(_on("native", P, target[:, :3], mask[:, :3], values[:, :3]),
                                "sart", max_iter=10, tol=0.0, dtype=np.float64)
    assert float64.state.plan is None
    assert caplog.text.count("6 channels") == 1 and caplog.text.count("dtype float64") == 1
    _assert_f32_close(wide.x, _dense_sart(P, target, mask, values, 10))
    np.testing.assert_allclose(float64.x, _dense_sart(P, target[:, :3], mask[:, :3],
                                                      values[:, :3], 10), atol=1e-6)


def test_a_plain_scipy_P_takes_the_fast_path_with_set_up_once(monkeypatch):
    if not native.available():
        pytest.skip("native kernels not built")
    monkeypatch.setattr(backends, "_CHOSEN", None)
    monkeypatch.delenv(backends.ENV_VARIABLE, raising=False)
    P, target, mask, values = _random_problem(8)
    P = sp.csr_array(P, dtype=np.float32)
    built = []
    original = native.NativeCSR.__init__

    def counting(self, *args, **kwargs):
        built.append(1)
        original(self, *args, **kwargs)

    monkeypatch.setattr(native.NativeCSR, "__init__", counting)
    first = solvers.solve(Problem(P, target, mask, values), "sart", max_iter=5, tol=0.0)
    after_first = len(built)
    second = solvers.solve(Problem(P, target, mask, values), "sart", max_iter=5, tol=0.0)
    assert first.state.plan is not None and first.state.operator.backend == "native"
    assert first.state.operator.shape == (P.shape[0], P.shape[1] - 4)  # compacted
    # compact P and P^T for the iterations, the full ones for the final evaluation: once
    assert 2 <= after_first <= 4 and len(built) == after_first
    np.testing.assert_array_equal(first.x, second.x)
    w1 = solvers.sart_weights(first.state.subproblem.source.operator)
    w2 = solvers.sart_weights(second.state.subproblem.source.operator)
    assert w1[0] is w2[0]  # the weights are cached on the one operator
