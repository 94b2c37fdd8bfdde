"""The construction kernels of a new operator (solvers.native: pair_runs_csr, compact_transpose,
move_rows, weighted_sum; solvers.kernels.SARTWorkspace) against independent references.

References: a brute-force Python count of the ray keys (pair runs); scipy's column compaction,
transpose and ``sum(axis=1)`` (compaction; the sums bit for bit); NumPy fancy indexing (row
moves); NumPy's ``out += w * a`` loop (blends, bit for bit); and SARTKernel on a fully validated
Problem (the workspace's iterates, bit for bit on the same target).
"""

from collections import Counter

import numpy as np
import pytest
import scipy.sparse as sp

import solvers
from solvers import OperatorError, native
from solvers.kernels import SARTKernel, SARTWorkspace

from native_helpers import assert_compaction_is_scipys

pytestmark = pytest.mark.skipif(not native.build_available(), reason="native construction kernels not built")


# ------------------------------------------------------------------------------------ pair runs


def _brute_pair_runs(row_keys, col_keys):
    """Row a C + b: Counter of the key sums of the rays lost on neither table, keys ascending."""
    S = row_keys.shape[1]
    indptr, indices, data = [0], [], []
    for a in range(row_keys.shape[0]):
        for b in range(col_keys.shape[0]):
            counts = Counter(int(row_keys[a, s]) + int(col_keys[b, s]) for s in range(S)
                             if row_keys[a, s] >= 0 and col_keys[b, s] >= 0)
            for key in sorted(counts):
                indices.append(key)
                data.append(np.float32(counts[key] * (1.0 / S)))
            indptr.append(len(indices))
    return np.array(indptr), np.array(indices, dtype=np.int64), np.array(data, dtype=np.float32)


@pytest.mark.parametrize("S", [1, 16, 64, 100, 130])
@pytest.mark.parametrize("separable", [True, False])
def test_pair_runs_match_a_brute_force_count(S, separable, nthreads):
    rng = np.random.default_rng(S)
    R, C, width = 7, 11, 50
    if separable:  # like P: row keys are multiples of the column range, a few distinct per row
        row_keys = rng.integers(0, 6, size=(R, S)) * width
        col_keys = rng.integers(10, 15, size=(C, S))
    else:  # any keys: sums of distinct pairs collide and come out of order
        row_keys = rng.integers(0, 9, size=(R, S))
        col_keys = rng.integers(0, 9, size=(C, S))
    row_keys[rng.random((R, S)) < 0.2] = -(1 << 29)
    col_keys[rng.random((C, S)) < 0.1] = -1
    row_keys[3] = -5  # a row of lost rays: empty rows of the result
    indptr, indices, data = native.pair_runs_csr(row_keys, col_keys)
    ref_indptr, ref_indices, ref_data = _brute_pair_runs(row_keys, col_keys)
    np.testing.assert_array_equal(indptr, ref_indptr)
    np.testing.assert_array_equal(indices, ref_indices)
    np.testing.assert_array_equal(data, ref_data)
    assert indptr.dtype == np.int64 and indices.dtype == np.int32 and data.dtype == np.float32


def test_pair_runs_errors():
    with pytest.raises(OperatorError, match="key tables"):
        native.pair_runs_csr(np.zeros((3, 4), int), np.zeros((3, 5), int))
    with pytest.raises(OperatorError, match="key tables"):
        native.pair_runs_csr(np.zeros((3, 4)), np.zeros((3, 4)))
    with pytest.raises(OperatorError, match="int32"):
        native.pair_runs_csr(np.full((2, 2), 1 << 30), np.full((2, 2), 1 << 30))


# ------------------------------------------------------------------------------------ compaction


def _matrix(m, n, density, seed, *, long_rows=False):
    rng = np.random.default_rng(seed)
    P = sp.random_array((m, n), density=density, rng=rng, format="csr", dtype=np.float64)
    P = sp.csr_array(P, dtype=np.float32)
    if long_rows:  # rows and columns of > 8 and > 128 entries: NumPy's pairwise sum blocks
        dense = P.toarray()
        dense[5, :] = rng.random(n)
        dense[:, 7] = rng.random(m)
        P = sp.csr_array(dense)
    P.data[::17] = 0.0  # explicit zeros reach their column
    return P


@pytest.mark.parametrize("shape,density,long_rows", [((300, 500), 0.02, False), ((400, 300), 0.05, True),
                                                     ((50, 2000), 0.001, False), ((1, 1), 1.0, False),
                                                     ((3000, 5000), 0.01, False)])  # threads split it
def test_compact_transpose_is_scipys(shape, density, long_rows, nthreads):
    P = _matrix(*shape, density, 3, long_rows=long_rows)
    P.has_canonical_format = True
    ct = native.compact_transpose(P, threads=nthreads)
    assert_compaction_is_scipys(ct, P)
    reduced = sp.csr_array(P[:, ct.columns])
    op = ct.native_operator()
    x = np.random.default_rng(0).random((ct.n_used, 3), dtype=np.float32)
    np.testing.assert_allclose(op.matvec(x), reduced @ x, rtol=1e-5, atol=1e-6)


def test_compact_transpose_reuses_its_workspace_and_refuses_malformed_matrices():
    workspace = {}
    first = native.compact_transpose(_matrix(200, 300, 0.05, 1), workspace=workspace)
    kept = {name: buffer for name, buffer in workspace.items()}
    second = native.compact_transpose(_matrix(200, 300, 0.04, 2), workspace=workspace)
    assert all(workspace[name] is buffer for name, buffer in kept.items())
    assert np.shares_memory(first.t_data, second.t_data)  # the same buffers, overwritten
    bad = sp.csr_array((np.ones(2, np.float32), np.array([0, 5], np.int32), np.array([0, 1, 2], np.int32)),
                       shape=(2, 6))
    bad.indices[1] = 9  # past the columns (scipy does not look again)
    with pytest.raises(OperatorError, match="column indices"):
        native.compact_transpose(bad)


# ------------------------------------------------------------------------------------ row moves, blends


def test_move_rows_gather_and_scatter_are_fancy_indexing():
    rng = np.random.default_rng(4)
    src = rng.random((50, 3), dtype=np.float32)
    index = rng.choice(50, size=20, replace=False)
    padded = np.zeros((20, 4), np.float32)
    native.move_rows(src, padded, index, channels=3, gather=True)
    np.testing.assert_array_equal(padded[:, :3], src[index])
    assert not padded[:, 3].any()
    out = np.full((50, 3), -1.0, np.float32)
    native.move_rows(padded, out, index, channels=3, gather=False)
    expected = np.full((50, 3), -1.0, np.float32)
    expected[index] = src[index]
    np.testing.assert_array_equal(out, expected)
    with pytest.raises(OperatorError, match="outside"):
        native.move_rows(src, padded, np.full(20, 50), channels=3, gather=True)
    with pytest.raises(OperatorError, match="float32"):
        native.move_rows(src.astype(np.float64), padded, index, channels=3, gather=True)


@pytest.mark.parametrize("terms", [1, 2, 4])
def test_weighted_sum_is_numpys_loop_bit_for_bit(terms, nthreads):
    rng = np.random.default_rng(terms)
    arrays = [rng.random((123, 457, 3), dtype=np.float32) for _ in range(terms)]
    weights = rng.random(terms)
    weights /= weights.sum()
    expected = np.zeros_like(arrays[0])
    for w, a in zip(weights, arrays):
        expected += np.float32(w) * a
    np.testing.assert_array_equal(native.weighted_sum(arrays, weights), expected)
    with pytest.raises(OperatorError, match="overlap"):
        native.weighted_sum(arrays, weights, out=arrays[0])


# ------------------------------------------------------------------------------------ workspace


def _constraints(n, c, seed, *, array_bounds=False):
    rng = np.random.default_rng(seed)
    mask = rng.random((n, c)) < 0.05
    values = np.where(rng.random((n, c)) < 0.5, 0.0, 1.0) * mask
    if not array_bounds:
        return mask, values, 0.0, 1.0
    lower = np.where(rng.random((n, 1)) < 0.3, 0.1, 0.0)
    values = np.where(mask, np.maximum(values, lower), 0.0)  # fixed values inside the bounds
    return mask, values, lower, 1.0


@pytest.mark.parametrize("c,array_bounds", [(3, False), (1, False), (3, True), (2, False)])
def test_workspace_iterates_are_sart_kernels_bit_for_bit(c, array_bounds):
    n = 700
    mask, values, lower, upper = _constraints(n, c, c, array_bounds=array_bounds)
    rng = np.random.default_rng(9)
    problems = []
    # operators of growing and shrinking size: the buffers are grown and reused
    for m, density, seed in ((200, 0.01, 1), (400, 0.02, 2), (150, 0.005, 3), (400, 0.02, 4)):
        P = _matrix(m, n, density, seed)
        target = (P @ rng.random((n, c), dtype=np.float32)).astype(np.float32)
        problems.append(solvers.Problem(solvers.fast_operator(P, backend="native"), target, mask, values,
                                        lower, upper))
    workspace = SARTWorkspace.of_problem(problems[0])
    for problem in problems:
        x0 = rng.random((n, c), dtype=np.float32) * 1.4 - 0.2
        kernel = SARTKernel(problem)
        x = kernel.start(x0)
        workspace.set_operator(problem.operator.matrix, target=problem.target)
        workspace.start(x0)
        for _ in range(5):
            kernel.step(x)
            workspace.step()
            np.testing.assert_array_equal(workspace.solution(), kernel.solution(x))
        assert workspace.n_used == kernel.compaction.n_used


def test_workspace_panel_target_is_P_times_the_panel():
    n, c = 500, 3
    mask, values, lower, upper = _constraints(n, c, 5)
    P = _matrix(300, n, 0.02, 6)
    panel = np.random.default_rng(1).random((n, c), dtype=np.float32)
    workspace = SARTWorkspace(mask, values, lower, upper)
    workspace.set_operator(P, panel=panel)
    np.testing.assert_allclose(workspace.plan._r[:, :c], P @ panel, rtol=1e-5, atol=1e-6)


def test_workspace_errors():
    n, c = 100, 3
    mask, values, lower, upper = _constraints(n, c, 7)
    workspace = SARTWorkspace(mask, values, lower, upper)
    with pytest.raises(OperatorError, match="set_operator"):
        workspace.start(np.zeros((n, c), np.float32))
    P = _matrix(40, n, 0.05, 8)
    with pytest.raises(OperatorError, match="exactly one"):
        workspace.set_operator(P)
    with pytest.raises(OperatorError, match="columns"):
        workspace.set_operator(_matrix(40, n + 1, 0.05, 8), panel=np.zeros((n + 1, c), np.float32))
    workspace.set_operator(P, panel=np.zeros((n, c), np.float32))
    with pytest.raises(OperatorError, match="x0"):
        workspace.start(np.zeros((n, c + 1), np.float32))
    with pytest.raises(OperatorError, match="fixed_mask"):
        SARTWorkspace(mask.astype(int), values)
    with pytest.raises(OperatorError, match="relaxation"):
        SARTWorkspace(mask, values, relaxation=2.0)
