"""A new pupil's set-up (solvers.kernels.SARTWorkspace and the construction kernels it calls)
against independent references: NumPy's projection of a start (clip, then the fixed values),
a dense float64 transcription of SART's step, scipy's column compaction and transpose, and
solvers.sart.reciprocal_weights (SART's weights rule). Every native path: both instruction
sets and 1 / 2 threads (conftest's ``isa`` and ``nthreads``)."""

import numpy as np
import pytest
import scipy.sparse as sp

from solvers import native
from solvers.kernels import SARTWorkspace
from solvers.sart import reciprocal_weights

from native_helpers import assert_compaction_is_scipys

pytestmark = pytest.mark.skipif(not native.build_available(), reason="native construction kernels not built")


def _clustered_matrix(m, n, seed, *, runs=40):
    """A sparse matrix whose reached columns come in runs with gaps (as a pupil sees part of
    every elemental image), runs crossing the compaction's blocks of 8 columns, the first and
    the last column reached, explicit zeros among the entries."""
    rng = np.random.default_rng(seed)
    starts = np.sort(rng.choice(np.arange(1, n - 20), size=runs, replace=False))
    pool = np.unique(np.concatenate([[0, n - 1], *[s + np.arange(rng.integers(1, 13)) for s in starts]]))
    rows, cols = [], []
    for i in range(m):
        picked = rng.choice(pool, size=rng.integers(0, 15), replace=False)
        rows += [i] * picked.size
        cols += list(picked)
    data = rng.random(len(rows)).astype(np.float32)
    data[::23] = 0.0
    P = sp.csr_array((data, (np.array(rows), np.array(cols))), shape=(m, n), dtype=np.float32)
    P.sum_duplicates()
    P.indices = P.indices.astype(np.int32)
    P.has_canonical_format = True
    return P


@pytest.mark.parametrize("shape,seed", [((60, 1003), 1), ((12000, 4093), 2), ((5, 40), 3)])
def test_compaction_of_clustered_columns_is_scipys(shape, seed, nthreads):
    P = _clustered_matrix(*shape, seed, runs=min(40, shape[1] // 30 + 2))
    ct = native.compact_transpose(P, threads=nthreads)
    assert_compaction_is_scipys(ct, P)


def test_compaction_reuses_buffers_holding_an_earlier_matrix():
    """A kept workspace's scratch holds the last matrix's counts and slots: a smaller matrix
    after a larger one is compacted as if fresh."""
    workspace = {}
    for seed, shape in ((4, (3000, 2000)), (5, (400, 2000)), (6, (3000, 2000))):
        P = _clustered_matrix(*shape, seed)
        ct = native.compact_transpose(P, workspace=workspace)
        fresh = native.compact_transpose(P)
        for name in ("columns", "indices", "t_indptr", "t_indices", "t_data", "row_sums", "col_sums"):
            np.testing.assert_array_equal(getattr(ct, name), getattr(fresh, name))


def test_native_reciprocal_weights_are_sarts_rule_bit_for_bit():
    rng = np.random.default_rng(0)
    tiny = np.finfo(np.float32).tiny
    sums = np.concatenate([rng.random(1000, dtype=np.float32) * 3, [0.0, -1.0, tiny, tiny / 8, 1e-38, 3e-39,
                                                                    np.inf, np.nan, 1.0, 3e38]]).astype(np.float32)
    for scale in (1.0, 1.3, 0.7):
        out = np.empty_like(sums)
        native._build.reciprocal_weights(sums, out, sums.size, scale)
        expected = reciprocal_weights(sums, np.dtype(np.float32))
        if scale != 1.0:
            with np.errstate(over="ignore"):  # 1 / 3e-39 times 1.3 is inf in float32, both ways
                expected = expected * np.float32(scale)
        np.testing.assert_array_equal(out, expected)


def _constraints(n, c, seed):
    rng = np.random.default_rng(seed)
    mask = rng.random((n, c)) < 0.08
    values = np.where(mask, rng.choice([0.0, 1.0, 0.4], size=(n, c)), 0.0)
    return mask, values


def _dense_sart(P, target, x, mask, values, lower, upper, relaxation, steps):
    """SART (eq. S.5, S.6) in float64 on the dense matrix, from the projected start ``x``."""
    A = P.toarray().astype(np.float64)
    rows, cols = A.sum(axis=1), A.sum(axis=0)
    w = np.divide(1.0, rows, out=np.zeros_like(rows), where=rows > 0)
    v = np.divide(1.0, cols, out=np.zeros_like(cols), where=cols > 0)
    x = x.astype(np.float64)
    for _ in range(steps):
        y = w[:, None] * (A @ x - target)
        x = np.clip(x - relaxation * v[:, None] * (A.T @ y), lower, upper)
        x = np.where(mask, values, x)
    return x


@pytest.mark.parametrize("c", [3, 1])
@pytest.mark.parametrize("bounds", ["unit", "narrow", "array"])
def test_the_start_is_projected_and_the_iterates_are_dense_sarts(c, bounds, isa, nthreads):
    n = 1200
    mask, values = _constraints(n, c, 3)
    rng = np.random.default_rng(5)
    if bounds == "unit":
        lower, upper = 0.0, 1.0
    elif bounds == "narrow":  # a range without 0: the padding lanes must be left alone
        lower, upper = 0.2, 0.9
    else:
        lower = np.where(rng.random((n, c)) < 0.3, 0.1, 0.0)
        upper = np.where(rng.random((n, c)) < 0.3, 0.8, 1.0)
    values = np.clip(values, lower, upper)
    workspace = SARTWorkspace(mask, values, lower, upper, relaxation=1.3)
    for seed in (7, 8):  # a second operator on the kept buffers
        P = _clustered_matrix(500, n, seed)
        panel = rng.random((n, c), dtype=np.float32)
        workspace.set_operator(P, panel=panel)
        x0 = rng.random((n, c)) * 1.6 - 0.3  # float64, outside the bounds
        workspace.start(x0)
        projected = np.where(mask, values, np.clip(x0, lower, upper)).astype(np.float32)
        columns = workspace.compaction.columns
        np.testing.assert_array_equal(workspace.plan.view_x(), projected[columns])
        assert np.all(workspace.plan._x[:, c:] == 0.0)  # the padding lanes stay zero
        # no step yet: the projected start everywhere
        np.testing.assert_array_equal(workspace.solution(), projected)
        workspace.step(4)
        got = workspace.solution()
        unreached = np.setdiff1d(np.arange(n), columns)
        np.testing.assert_array_equal(got[unreached], projected[unreached])
        target = P.astype(np.float64) @ panel.astype(np.float64)
        expected = _dense_sart(P, target, projected, mask, values, lower, upper, 1.3, 4)
        np.testing.assert_allclose(got, expected, rtol=2e-4, atol=2e-5)
        assert np.all(got[mask] == np.asarray(values, np.float32)[mask])


def test_solution_needs_a_start_after_each_operator():
    n, c = 300, 3
    mask, values = _constraints(n, c, 1)
    workspace = SARTWorkspace(mask, values)
    P = _clustered_matrix(100, n, 2)
    workspace.set_operator(P, panel=np.zeros((n, c), np.float32))
    with pytest.raises(Exception, match="start"):
        workspace.solution()
    first = np.full((n, c), 0.25)
    workspace.start(first)
    np.testing.assert_array_equal(workspace.solution()[~mask], 0.25)
    workspace.set_operator(_clustered_matrix(100, n, 3), panel=np.zeros((n, c), np.float32))
    with pytest.raises(Exception, match="start"):
        workspace.solution()
    workspace.start(np.full((n, c), 0.75))  # the projected start is made again for the new x0
    unreached = np.setdiff1d(np.arange(n), workspace.compaction.columns)
    np.testing.assert_array_equal(workspace.solution()[unreached][~mask[unreached]], 0.75)


def test_set_target_is_a_fresh_set_up_on_the_new_panel_bit_for_bit(nthreads):
    n, c = 900, 3
    mask, values = _constraints(n, c, 4)
    P = _clustered_matrix(400, n, 9)
    rng = np.random.default_rng(2)
    first, second = rng.random((n, c), dtype=np.float32), rng.random((n, c), dtype=np.float32)
    x0 = rng.random((n, c), dtype=np.float32)
    kept, fresh = SARTWorkspace(mask, values), SARTWorkspace(mask, values)
    kept.set_operator(P, panel=first)
    kept.start(x0)
    kept.step(2)
    operator = kept.operator
    kept.set_target(panel=second)
    assert kept.operator is operator  # no new compaction
    with pytest.raises(Exception, match="start"):
        kept.solution()
    fresh.set_operator(P, panel=second)
    for ws in (kept, fresh):
        ws.start(x0)
        ws.step(3)
    np.testing.assert_array_equal(kept.solution(), fresh.solution())
    target = (P @ first).astype(np.float32)
    kept.set_target(target=target)
    np.testing.assert_allclose(kept.plan._r[:, :c], P.astype(np.float64) @ first, rtol=1e-5, atol=1e-6)
    with pytest.raises(Exception, match="exactly one"):
        kept.set_target()
