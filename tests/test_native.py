"""The native kernels (solvers.native) against independent references.

References: scipy.sparse products in float64 on the float32-rounded matrix and vectors (the
products), a dense NumPy transcription of eq. S.5 / S.6 with clamping and fixing (SART), and
scipy's float64 row / column sums. Every product test runs on both instruction-set paths the CPU
offers and on 1 and 2 threads; results must be bit-identical across thread counts (the kernels
split rows into fixed blocks, see solvers/native.py).
"""

import os
import shutil
import subprocess
import sys
import sysconfig
import time

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from solvers import OperatorError, OptionError, native



def _compiler_present() -> bool:
    cc = (sysconfig.get_config_var("CC") or "cc").split()[0]
    return shutil.which(cc) is not None


@pytest.fixture(autouse=True)
def _require_native(request):
    """Skip without the extension, except the test that says it should have been built."""
    if not native.available() and request.node.name != "test_extension_is_built_where_a_compiler_exists":
        pytest.skip(f"native kernels not built: {native.unavailable_reason()}")


@pytest.mark.skipif(not _compiler_present(), reason="no C compiler: the extension is optional")
def test_extension_is_built_where_a_compiler_exists():
    # A silent fallback to scipy would hide a broken build.
    assert native.available(), native.unavailable_reason()


@pytest.fixture
def restore_settings():
    isa, threads = native.isa(), native.threads()
    yield
    native.set_isa(isa)
    native.set_threads(threads)


# ------------------------------------------------------------------------------------ references


def _random_matrix(m, n, density, seed, *, empty_rows=(), empty_cols=()):
    """Nonnegative random CSR with chosen rows / columns emptied."""
    rng = np.random.default_rng(seed)
    P = sp.random_array((m, n), density=density, rng=rng, format="lil", dtype=np.float64)
    P = sp.csr_array(P)
    keep_r = np.ones(m)
    keep_r[list(empty_rows)] = 0
    keep_c = np.ones(n)
    keep_c[list(empty_cols)] = 0
    P = sp.csr_array(sp.diags_array(keep_r) @ P @ sp.diags_array(keep_c))
    P.eliminate_zeros()
    return P


def _ref_product(P, x):
    """P @ x in float64 on the float32-rounded P and x: what an exact float32-input product is."""
    P32 = sp.csr_array(P, dtype=np.float32).astype(np.float64)
    return P32 @ np.asarray(x, dtype=np.float32).astype(np.float64)


def _assert_close(got, ref, P, x):
    """Float32 agreement to 1e-5 relative to the scale |P| |x| of the sums."""
    scale = np.max(np.abs(_ref_product(abs(P), np.abs(np.asarray(x, np.float64)))), initial=0.0)
    err = np.max(np.abs(np.asarray(got, np.float64) - ref), initial=0.0)
    assert err <= 1e-5 * max(scale, 1e-30), (err, scale)


@pytest.fixture(scope="module")
def random_P():
    # 300 x 200 with 5 empty rows and 7 empty columns
    return _random_matrix(300, 200, 0.05, 1, empty_rows=[0, 17, 18, 150, 299], empty_cols=[0, 3, 4, 99, 150, 198, 199])


@pytest.fixture(scope="module")
def defectfix_P(small_geometry):
    """A real P: the prototype's optics on a 160 x 90 panel, 1x retina."""
    from defectfix.projection import build_projection

    return sp.csr_array(build_projection(small_geometry, retina_oversample=1.0, cache=False).matrix)


# ---------------------------------------------------------------------------------------- products


@pytest.mark.parametrize("channels", [1, 2, 3, 4, 6])
def test_products_match_scipy_on_random_P(random_P, channels, isa, nthreads):
    P = random_P
    assert np.any(np.diff(P.indptr) == 0) and np.any(np.bincount(P.indices, minlength=P.shape[1]) == 0)
    op = native.NativeCSR(P)
    rng = np.random.default_rng(channels)
    x = rng.standard_normal((P.shape[1], channels)).astype(np.float32)
    y = rng.standard_normal((P.shape[0], channels)).astype(np.float32)
    _assert_close(op.matvec(x), _ref_product(P, x), P, x)
    _assert_close(op.rmatvec(y), _ref_product(P.T, y), P.T, y)
    # empty rows give exact zeros; empty columns of P are empty rows of P^T
    assert np.all(op.matvec(x)[np.diff(P.indptr) == 0] == 0)
    assert np.all(op.rmatvec(y)[np.bincount(P.indices, minlength=P.shape[1]) == 0] == 0)


def test_products_match_scipy_on_a_defectfix_projection(defectfix_P, isa, nthreads):
    P = defectfix_P
    op = native.NativeCSR(P)
    rng = np.random.default_rng(0)
    x = rng.random((P.shape[1], 3), dtype=np.float32)
    y = rng.random((P.shape[0], 3), dtype=np.float32)
    _assert_close(op.matvec(x), _ref_product(P, x), P, x)
    _assert_close(op.rmatvec(y), _ref_product(P.T, y), P.T, y)
    r = (_ref_product(P, x) * 0.9).astype(np.float32)
    g, objective = op.gradient(x, r)
    residual = _ref_product(P, x) - r
    _assert_close(g, _ref_product(P.T, residual), P.T, np.abs(residual))
    assert objective == pytest.approx(0.5 * np.sum(residual ** 2), rel=1e-4)


def test_residual_and_its_norm(random_P, isa, nthreads):
    P = random_P
    op = native.NativeCSR(P)
    rng = np.random.default_rng(3)
    x = rng.random((P.shape[1], 3))
    r = rng.random((P.shape[0], 3))
    res, sq = op.residual(x, r)
    ref = _ref_product(P, x) - r.astype(np.float32)
    _assert_close(res, ref, P, x)
    # the norm is the float64 sum of the float32 residual's squares
    assert sq == pytest.approx(np.sum(res.astype(np.float64) ** 2), rel=1e-12)


def test_one_dimensional_vectors(random_P):
    op = native.NativeCSR(random_P)
    x = np.linspace(0, 1, random_P.shape[1])
    out = op.matvec(x)
    assert out.shape == (random_P.shape[0],) and out.dtype == np.float32
    _assert_close(out, _ref_product(random_P, x), random_P, x)
    res, _ = op.residual(x, np.ones(random_P.shape[0]))
    assert res.shape == (random_P.shape[0],)


@pytest.mark.parametrize("dtype", [np.float16, np.float32, np.float64])
def test_every_float_dtype_is_accepted_and_converted(random_P, dtype):
    op = native.NativeCSR(random_P)
    x = np.random.default_rng(0).random((random_P.shape[1], 3)).astype(dtype)
    out = op.matvec(x)
    assert out.dtype == np.float32
    _assert_close(out, _ref_product(random_P, x.astype(np.float32)), random_P, x)


@pytest.mark.parametrize("matrix_dtype", [np.float32, np.float64])
@pytest.mark.parametrize("fmt", ["csr", "csc", "coo"])
def test_matrix_formats_and_dtypes(random_P, matrix_dtype, fmt):
    P = random_P.astype(matrix_dtype).asformat(fmt)
    op = native.NativeCSR(P)
    x = np.random.default_rng(0).random((P.shape[1], 2), dtype=np.float32)
    _assert_close(op.matvec(x), _ref_product(random_P, x), random_P, x)
    assert op.dtype == np.float32 and op.shape == P.shape and op.nnz == random_P.nnz


def test_duplicates_are_summed_without_touching_the_caller(random_P):
    coo = sp.coo_array(([1.0, 2.0, 4.0], ([0, 0, 1], [1, 1, 2])), shape=(2, 3))
    csr = sp.csr_array((coo.data, (coo.row, coo.col)), shape=coo.shape)  # duplicates kept
    csr.has_canonical_format = False
    data_before = csr.data.copy()
    op = native.NativeCSR(csr)
    assert op.matvec(np.ones(3)).tolist() == [3.0, 4.0]
    assert np.array_equal(csr.data, data_before)


def test_non_contiguous_inputs(random_P):
    op = native.NativeCSR(random_P)
    rng = np.random.default_rng(2)
    wide = rng.random((random_P.shape[1], 8), dtype=np.float32)
    strided = wide[:, ::2]  # (N, 4), columns two floats apart
    fortran = np.asfortranarray(wide[:, :3])
    transposed = np.ascontiguousarray(wide[:, :2].T).T  # (N, 2) view of a (2, N) array
    for x in (strided, fortran, transposed, wide[::1, 1:4]):
        assert not x.flags.c_contiguous
        _assert_close(op.matvec(x), _ref_product(random_P, x), random_P, x)


def test_out_argument(random_P):
    op = native.NativeCSR(random_P)
    x = np.ones((random_P.shape[1], 3), np.float32)
    out = np.full((random_P.shape[0], 3), np.nan, np.float32)
    assert op.matvec(x, out=out) is out
    _assert_close(out, _ref_product(random_P, x), random_P, x)
    for bad in (np.empty((random_P.shape[0], 3), np.float64), np.empty((random_P.shape[0], 2), np.float32),
                np.empty((3, random_P.shape[0]), np.float32).T, [[0.0] * 3] * random_P.shape[0]):
        with pytest.raises(OperatorError, match="out of matvec"):
            op.matvec(x, out=bad)
    square = native.NativeCSR(sp.eye_array(4, format="csr"))
    v = np.ones((4, 2), np.float32)
    with pytest.raises(OperatorError, match="must not overlap"):
        square.matvec(v, out=v)


def test_a_given_transpose_or_none(random_P):
    PT = sp.csr_array(random_P.T, dtype=np.float32)
    op = native.NativeCSR(random_P.astype(np.float32), transpose=PT)
    assert op.has_transpose and np.shares_memory(op._transposed("test").data, PT.data)  # shared, not copied
    y = np.random.default_rng(4).random((random_P.shape[0], 3), dtype=np.float32)
    _assert_close(op.rmatvec(y), _ref_product(random_P.T, y), random_P.T, y)
    only_p = native.NativeCSR(random_P, transpose=False)
    assert not only_p.has_transpose and only_p.nbytes == random_P.nnz * 8 + (random_P.shape[0] + 1) * 4
    x = np.ones((random_P.shape[1], 2), np.float32)
    _assert_close(only_p.matvec(x), _ref_product(random_P, x), random_P, x)
    for call in (lambda: only_p.rmatvec(y), lambda: only_p.gradient(x, y[:, :2]), only_p.col_sums,
                 lambda: only_p.sart(y, row_weights=np.ones(len(y)), step=np.ones(len(x)))):
        with pytest.raises(OperatorError, match="transpose=False"):
            call()
    with pytest.raises(OperatorError, match="must have shape"):
        native.NativeCSR(random_P, transpose=random_P)


def test_row_and_column_sums_in_float64(random_P):
    op = native.NativeCSR(random_P)
    dense = random_P.toarray().astype(np.float32).astype(np.float64)  # exact float64 sums of float32 values
    np.testing.assert_allclose(op.row_sums(), dense.sum(axis=1), rtol=1e-14, atol=0)
    np.testing.assert_allclose(op.col_sums(), dense.sum(axis=0), rtol=1e-14, atol=0)
    assert op.row_sums().dtype == np.float64


def test_nbytes_counts_P_and_its_transpose(random_P):
    op = native.NativeCSR(random_P)
    m, n = random_P.shape
    assert random_P.indptr.dtype == np.int32  # scipy's row pointers are used as they are
    assert op.nbytes == 2 * random_P.nnz * 8 + (m + 1) * 4 + (n + 1) * 4


def test_int64_and_int32_row_pointers_give_the_same_products(random_P, isa, nthreads):
    wide = sp.csr_array((random_P.data, random_P.indices.astype(np.int64), random_P.indptr.astype(np.int64)),
                        shape=random_P.shape)
    narrow, wide_op = native.NativeCSR(random_P), native.NativeCSR(wide)
    assert narrow._p.indptr.dtype == np.int32 and wide_op._p.indptr.dtype == np.int64
    rng = np.random.default_rng(9)
    x = rng.random((random_P.shape[1], 3), dtype=np.float32)
    y = rng.random((random_P.shape[0], 3), dtype=np.float32)
    np.testing.assert_array_equal(narrow.matvec(x), wide_op.matvec(x))
    np.testing.assert_array_equal(narrow.rmatvec(y), wide_op.rmatvec(y))
    _assert_close(narrow.matvec(x), _ref_product(random_P, x), random_P, x)
    plans = [op.sart(y, row_weights=np.ones(random_P.shape[0], np.float32),
                     step=np.full(random_P.shape[1], 0.1, np.float32)) for op in (narrow, wide_op)]
    for plan in plans:
        plan.start(x)
        plan.run(5)
    np.testing.assert_array_equal(plans[0].x, plans[1].x)
    with pytest.raises(ValueError, match="int64 or int32"):  # another width is refused by the kernel
        native._kernels.rowpass(random_P.indptr.astype(np.int16), random_P.indices, random_P.data,
                                random_P.shape[0], 3, x, random_P.shape[1], 3, None, 3, None, 3, None, 0, 3,
                                np.empty_like(y), 3, False)


def test_results_are_bit_identical_across_thread_counts(defectfix_P, isa, restore_settings):
    P = defectfix_P
    op = native.NativeCSR(P)
    rng = np.random.default_rng(5)
    x = rng.random((P.shape[1], 3), dtype=np.float32)
    r = rng.random((P.shape[0], 3), dtype=np.float32)
    outputs = []
    for n in (1, 2, 3):
        native.set_threads(n)
        res, sq = op.residual(x, r)
        plan = _plan_for(op, r, relaxation=1.0)
        plan.start(np.zeros_like(x))
        objectives, changes = plan.run(5)
        outputs.append((op.matvec(x), op.rmatvec(r), res, sq, plan.x, objectives, changes))
    for other in outputs[1:]:
        for a, b in zip(outputs[0], other):
            assert np.array_equal(a, b)


def test_products_from_several_python_threads(defectfix_P, restore_settings):
    from concurrent.futures import ThreadPoolExecutor

    native.set_threads(2)
    op = native.NativeCSR(defectfix_P)
    xs = [np.random.default_rng(k).random((defectfix_P.shape[1], 3), dtype=np.float32) for k in range(4)]
    expected = [op.matvec(x) for x in xs]
    with ThreadPoolExecutor(4) as pool:  # the GIL is released: the calls overlap
        results = list(pool.map(lambda k: [op.matvec(xs[k]) for _ in range(10)], range(4)))
    for k, runs in enumerate(results):
        assert all(np.array_equal(run, expected[k]) for run in runs)


# ------------------------------------------------------------------------------------------- SART


def _weights(P, dtype=np.float64):
    rows = np.asarray(P.sum(axis=1, dtype=np.float64)).reshape(-1)
    cols = np.asarray(P.sum(axis=0, dtype=np.float64)).reshape(-1)
    w = np.where(rows > 0, 1.0 / np.where(rows > 0, rows, 1.0), 0.0)
    v = np.where(cols > 0, 1.0 / np.where(cols > 0, cols, 1.0), 0.0)
    return w.astype(dtype), v.astype(dtype)


def _plan_for(op, r, *, relaxation, **kwargs):
    w, v = _weights(op.matrix)
    return op.sart(r, row_weights=w.astype(np.float32), step=(relaxation * v).astype(np.float32), **kwargs)


def _dense_sart(P, r, x0, w, v, relaxation, lower, upper, mask, values, iterations):
    """Eq. S.5 / S.6 with relaxation, then clip and fix, in float64 on a dense P."""
    A = P.toarray().astype(np.float32).astype(np.float64)
    x = x0.astype(np.float64)
    objectives, changes = [], []
    for _ in range(iterations):
        old = x
        x = x - relaxation * v[:, None] * (A.T @ (w * (A @ x - r)))
        x = np.minimum(np.maximum(x, lower), upper)
        if mask is not None:
            x = np.where(mask, values, x)
        objectives.append(0.5 * np.sum((A @ x - r) ** 2))
        changes.append(np.linalg.norm(x - old) / max(np.linalg.norm(old), np.finfo(np.float32).tiny))
    return x, np.array(objectives), np.array(changes)


@pytest.mark.parametrize("channels", [1, 2, 3, 4])
@pytest.mark.parametrize("weights", ["full", "free"])
def test_sart_plan_matches_a_dense_transcription(random_P, channels, weights, isa, nthreads):
    P = random_P
    m, n = P.shape
    rng = np.random.default_rng(10 + channels)
    truth = rng.random((n, channels))
    r = (_ref_product(P, truth) + 0.05 * rng.standard_normal((m, channels))).astype(np.float32)
    mask = rng.random((n, channels)) < 0.1
    values = np.where(rng.random((n, channels)) < 0.5, 0.0, 1.0)
    lower = np.full((n, channels), 0.05)
    lower[::7] = -np.inf
    upper = 0.9
    relaxation = 1.5
    w, v = _weights(P)
    if weights == "free":  # per channel, from the free columns only (SART's 'free')
        free_rows = _ref_product(P, (~mask).astype(np.float64))
        w_used = np.where(free_rows > 0, 1.0 / np.where(free_rows > 0, free_rows, 1.0), 0.0)
    else:
        w_used = w[:, None]
    x0 = np.where(mask, values, np.clip(rng.random((n, channels)), np.maximum(lower, -1), upper))
    x_ref, obj_ref, change_ref = _dense_sart(P, r.astype(np.float64), x0.astype(np.float32), w_used, v, relaxation,
                                             lower, upper, mask, values, 20)

    op = native.NativeCSR(P)
    plan = op.sart(r, row_weights=w_used.astype(np.float32) if weights == "free" else w.astype(np.float32),
                   step=(relaxation * v).astype(np.float32), lower=lower, upper=upper, fixed_mask=mask,
                   fixed_values=values, store_residual=True)
    plan.start(x0)
    objectives, changes = plan.run(20)
    x = plan.x
    assert x.shape == (n, channels) and x.dtype == np.float32
    np.testing.assert_allclose(x, x_ref, rtol=0, atol=1e-5)
    np.testing.assert_allclose(objectives, obj_ref, rtol=1e-4)
    np.testing.assert_allclose(changes, change_ref, rtol=1e-3, atol=1e-7)
    assert np.array_equal(x[mask], values[mask].astype(np.float32))  # fixed entries exact
    free = ~mask  # fixed values may lie outside the bounds (fixing comes after clamping)
    assert np.all(x[free] <= np.float32(upper)) and np.all(x[free] >= lower[free].astype(np.float32))
    np.testing.assert_allclose(plan.residual, _ref_product(P, x) - r, atol=1e-5)
    assert plan.iteration == 20 and plan.objective == objectives[-1]


@pytest.mark.parametrize("method", ["sart", "pg"])
def test_a_read_only_rgb_target_is_read_in_place_and_iterates_as_a_padded_copy(random_P, method, isa, nthreads):
    P = random_P
    m, n = P.shape
    rng = np.random.default_rng(21)
    r = (_ref_product(P, rng.random((n, 3))) + 0.05 * rng.standard_normal((m, 3))).astype(np.float32)
    shared = r.copy()
    shared.flags.writeable = False
    mask = rng.random((n, 3)) < 0.1
    values = np.where(rng.random((n, 3)) < 0.5, 0.0, 1.0)
    x0 = np.where(mask, values, rng.random((n, 3))).astype(np.float32)
    w, v = _weights(P)
    op = native.NativeCSR(P)

    def plan_for(target):
        if method == "sart":
            return op.sart(target, row_weights=w.astype(np.float32), step=v.astype(np.float32),
                           fixed_mask=mask, fixed_values=values)
        return native.ProjectedGradientPlan(op, target, step=(0.5 * v).astype(np.float32),
                                            fixed_mask=mask, fixed_values=values)

    def run(plan, steps=12):
        plan.start(x0)
        for _ in range(steps):
            plan.step() if method == "sart" else plan.step(0.3)
        return np.array(plan.view_x()), plan.objective

    padded, in_place = plan_for(r), plan_for(shared)
    assert np.shares_memory(in_place._r, shared) and in_place._r.shape == (m, 3)
    assert padded._r.shape == (m, 4) and not np.shares_memory(padded._r, r)
    x_padded, f_padded = run(padded)
    x_shared, f_shared = run(in_place)
    np.testing.assert_array_equal(x_shared, x_padded)
    assert f_shared == f_padded
    if method == "sart":  # and both are eq. S.5 (dense transcription)
        x_ref, _, _ = _dense_sart(P, r.astype(np.float64), x0, w[:, None], v, 1.0, 0.0, 1.0, mask, values, 12)
        np.testing.assert_allclose(x_shared, x_ref, rtol=0, atol=1e-5)
    # a new target: the shared plan takes a buffer of its own and leaves the caller's array alone
    new = (0.5 * r).astype(np.float32)
    in_place.set_target(new)
    padded.set_target(new)
    assert not np.shares_memory(in_place._r, shared)
    np.testing.assert_array_equal(shared, r)
    np.testing.assert_array_equal(run(in_place)[0], run(padded)[0])


def test_sart_plan_equals_the_sart_solver(defectfix_P, restore_settings):
    """The plan iterates exactly what solvers.SART does (float32 rounding apart)."""
    import solvers

    P = defectfix_P
    m, n = P.shape
    rng = np.random.default_rng(7)
    truth = rng.random((n, 3), dtype=np.float32)
    r = (P @ truth).astype(np.float32)
    mask = rng.random((n, 3)) < 0.02
    values = np.where(rng.random((n, 3)) < 0.5, 0.0, 1.0)
    result = solvers.SART(max_iter=20, tol=0.0, relaxation=1.2).run(solvers.Problem(P, r, mask, values))
    w, v = solvers.sart_weights(solvers.SparseOperator(P), dtype=np.float32)
    op = native.NativeCSR(P)
    plan = op.sart(r, row_weights=w, step=(np.float32(1.2) * v), fixed_mask=mask, fixed_values=values)
    plan.start(np.where(mask, values, 0.0))  # SART's projected zero start
    objectives, changes = plan.run(20)
    np.testing.assert_allclose(plan.x, result.x, atol=1e-5)
    # both converge to float32 rounding noise: compare against the scale of the first iterate
    np.testing.assert_allclose(objectives, [h["objective"] for h in result.history], rtol=1e-4,
                               atol=1e-7 * objectives[0])
    np.testing.assert_allclose(changes, [h["change"] for h in result.history], rtol=1e-3, atol=1e-5)


def test_sart_run_stops_at_tol(random_P):
    op = native.NativeCSR(random_P)
    r = _ref_product(random_P, np.full((random_P.shape[1], 3), 0.5)).astype(np.float32)
    plan = _plan_for(op, r, relaxation=1.0)
    plan.start(np.zeros((random_P.shape[1], 3)))
    objectives, changes = plan.run(500, tol=1e-3)
    assert len(changes) < 500 and changes[-1] < 1e-3 and np.all(changes[:-1] >= 1e-3)


def test_sart_plan_errors(random_P):
    op = native.NativeCSR(random_P)
    m, n = random_P.shape
    w, v = _weights(random_P, np.float32)
    with pytest.raises(OperatorError, match="1 to 4 channels"):
        op.sart(np.zeros((m, 5)), row_weights=w, step=v)
    with pytest.raises(OperatorError, match="row_weights must have shape"):
        op.sart(np.zeros((m, 3)), row_weights=w[:-1], step=v)
    with pytest.raises(OperatorError, match="step must be"):
        op.sart(np.zeros((m, 3)), row_weights=w, step=v[:, None].repeat(2, 1))
    with pytest.raises(OperatorError, match="lower must be a scalar or broadcast"):
        op.sart(np.zeros((m, 3)), row_weights=w, step=v, lower=np.zeros((n, 2)))
    with pytest.raises(OperatorError, match="fixed_mask must be a bool array"):
        op.sart(np.zeros((m, 3)), row_weights=w, step=v, fixed_mask=np.zeros((n, 3)))
    with pytest.raises(OperatorError, match="needs fixed_values"):
        op.sart(np.zeros((m, 3)), row_weights=w, step=v, fixed_mask=np.ones((n, 3), bool))
    plan = op.sart(np.zeros((m, 3)), row_weights=w, step=v)
    with pytest.raises(OperatorError, match="start"):
        plan.step()
    with pytest.raises(OperatorError, match="SART start must have shape"):
        plan.start(np.zeros((n, 2)))
    with pytest.raises(OperatorError, match="store_residual"):
        plan.residual
    with pytest.raises(OptionError, match="iterations"):
        plan.run(-1)


# ------------------------------------------------------------------------------------ bad input


def test_bad_matrices():
    with pytest.raises(OperatorError, match="scipy sparse"):
        native.NativeCSR(np.eye(3))
    with pytest.raises(OperatorError, match="real floating-point values"):
        native.NativeCSR(sp.csr_array(np.eye(3, dtype=np.int64)))
    with pytest.raises(OperatorError, match="real floating-point values"):
        native.NativeCSR(sp.csr_array(np.eye(3, dtype=np.complex128)))
    broken = sp.csr_array((np.ones(2), np.array([0, 5]), np.array([0, 1, 2])), shape=(2, 3))
    with pytest.raises(OperatorError, match="column indices"):
        native.NativeCSR(broken)


def test_bad_vectors(random_P):
    op = native.NativeCSR(random_P)
    m, n = random_P.shape
    with pytest.raises(OperatorError, match=rf"matvec must have shape \({n}, C\)"):
        op.matvec(np.ones((n + 1, 3)))
    with pytest.raises(OperatorError, match=rf"rmatvec must have shape \({m}, C\)"):
        op.rmatvec(np.ones((n, 3)))
    with pytest.raises(OperatorError, match="must have shape"):
        op.matvec(np.ones((n, 3, 1)))
    for dtype in (np.int32, np.bool_, np.complex64, object):
        with pytest.raises(OperatorError, match="real floating-point array"):
            op.matvec(np.ones((n, 3), dtype=dtype))
    with pytest.raises(OperatorError, match="target of residual"):
        op.residual(np.ones((n, 3)), np.ones((m, 2)))


def test_settings(restore_settings):
    assert set(native.isas()) >= {"baseline"}
    for name in native.isas():
        assert native.set_isa(name) == name == native.isa()
    assert native.set_isa("auto") == native.isas()[-1]
    with pytest.raises(OptionError, match="isa must be one of"):
        native.set_isa("sse9")
    assert native.set_threads(2) == native.threads() == 2
    assert native.set_threads(None) == native.default_threads()
    for bad in (0, -1, 1.5, True, "2"):
        with pytest.raises(OptionError, match="threads must be a positive integer"):
            native.set_threads(bad)


def test_default_threads_follow_the_affinity(monkeypatch):
    monkeypatch.delenv("SOLVERS_NATIVE_THREADS", raising=False)
    assert native.default_threads() == len(os.sched_getaffinity(0))
    monkeypatch.setenv("SOLVERS_NATIVE_THREADS", "3")
    assert native.default_threads() == 3
    monkeypatch.setenv("SOLVERS_NATIVE_THREADS", "many")
    with pytest.raises(OptionError, match="SOLVERS_NATIVE_THREADS"):
        native.default_threads()


def _python(code: str, **env) -> str:
    full_env = dict(os.environ, **env)
    out = subprocess.run([sys.executable, "-c", code], env=full_env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def test_environment_overrides():
    code = "from solvers import native; print(native.isa(), native.threads())"
    assert _python(code, SOLVERS_NATIVE_ISA="baseline", SOLVERS_NATIVE_THREADS="1") == "baseline 1"
    assert _python(code, SOLVERS_NATIVE_ISA="auto", SOLVERS_NATIVE_THREADS="2") == f"{native.isas()[-1]} 2"
    # a bad value is a warning at import, never an import error
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         env=dict(os.environ, SOLVERS_NATIVE_ISA="sse9", SOLVERS_NATIVE_THREADS="many"))
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == [native.isas()[-1], str(len(os.sched_getaffinity(0)))]
    assert "SOLVERS_NATIVE_ISA" in out.stderr and "SOLVERS_NATIVE_THREADS" in out.stderr
    code = "import os; from solvers import native; print(os.environ['OMP_WAIT_POLICY'])"
    assert _python(code) == os.environ.get("OMP_WAIT_POLICY", "PASSIVE")


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs fork")
def test_a_forked_child_runs_single_threaded_and_does_not_hang(restore_settings):
    # large enough for a 2-thread pass (small calls run on one thread, see module.c)
    big = _random_matrix(3000, 2000, 0.03, 7)
    op = native.NativeCSR(big)
    x = np.ones((big.shape[1], 3), np.float32)
    native.set_threads(2)
    expected = op.matvec(x)  # the parent has run a 2-thread pass
    pid = os.fork()
    if pid == 0:  # child: must finish, on one thread, with the same result
        ok = native.threads() == 1 and np.array_equal(op.matvec(x), expected) and native.set_threads(2) == 1
        os._exit(0 if ok else 1)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            assert os.waitstatus_to_exitcode(status) == 0
            return
        time.sleep(0.05)
    os.kill(pid, 9)
    os.waitpid(pid, 0)
    pytest.fail("the forked child hung")


# ------------------------------------------------------------------------------------- hypothesis


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(m=st.integers(0, 40), n=st.integers(0, 40), channels=st.integers(1, 5),
       density=st.floats(0.0, 1.0), seed=st.integers(0, 2 ** 16), one_dim=st.booleans())
def test_products_on_any_shape(m, n, channels, density, seed, one_dim):
    rng = np.random.default_rng(seed)
    A = np.where(rng.random((m, n)) < density, rng.standard_normal((m, n)), 0.0)
    P = sp.csr_array(A)
    op = native.NativeCSR(P)
    shape_x = (n,) if one_dim else (n, channels)
    shape_y = (m,) if one_dim else (m, channels)
    x = rng.standard_normal(shape_x).astype(np.float32)
    y = rng.standard_normal(shape_y).astype(np.float32)
    A32 = A.astype(np.float32).astype(np.float64)
    got_x, got_y = op.matvec(x), op.rmatvec(y)
    assert got_x.shape == shape_y and got_y.shape == shape_x
    tol_x = 1e-5 * max(np.max(np.abs(A32) @ np.abs(x.astype(np.float64)), initial=0.0), 1e-30)
    tol_y = 1e-5 * max(np.max(np.abs(A32.T) @ np.abs(y.astype(np.float64)), initial=0.0), 1e-30)
    assert np.max(np.abs(got_x - A32 @ x), initial=0.0) <= tol_x
    assert np.max(np.abs(got_y - A32.T @ y), initial=0.0) <= tol_y


@pytest.mark.skipif(not native.available(), reason="native kernels not built")
@pytest.mark.parametrize("nthreads_", [1, 2])
def test_passes_flush_subnormals_and_leave_the_callers_floating_point_mode_alone(nthreads_):
    # subnormal floats cost a microcode assist per operation on x86: the passes flush them to
    # zero (FTZ / DAZ) on their own threads only
    import platform

    tiny = np.float32(1e-39)  # below float32's smallest normal (1.18e-38)
    assert 0 < tiny < np.finfo(np.float32).tiny
    n = 70_000  # over the parallel threshold, so that 2 threads run
    matrix = sp.csr_array((np.ones(n, np.float32), np.arange(n), np.arange(n + 1)), shape=(n, n))
    x = np.full((n, 1), tiny, dtype=np.float32)
    previous = native.threads()
    native.set_threads(nthreads_)
    try:
        product = native.NativeCSR(matrix).matvec(x)
    finally:
        native.set_threads(previous)
    if platform.machine().lower() in ("x86_64", "amd64"):
        assert not product.any()  # 1 * subnormal read as 0
    else:
        np.testing.assert_array_equal(product, x)
    assert (x * np.float32(1.0))[0, 0] == tiny  # NumPy here still sees subnormals
