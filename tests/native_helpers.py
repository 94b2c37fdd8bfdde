"""Oracles shared by the tests of the native construction kernels (not a test module)."""

import numpy as np
import scipy.sparse as sp


def assert_compaction_is_scipys(ct, P):
    """``native.compact_transpose(P)`` equals scipy's column compaction, transpose and row /
    column sums of ``P`` (the sums bit for bit: ``sum(axis=1)`` in float32, SART's weights'
    input)."""
    columns = np.flatnonzero(np.bincount(P.indices, minlength=P.shape[1]) > 0)
    np.testing.assert_array_equal(ct.columns, columns)
    reduced = sp.csr_array(P[:, columns])
    reduced.sort_indices()
    np.testing.assert_array_equal(ct.indptr, P.indptr)
    np.testing.assert_array_equal(ct.indices, reduced.indices)
    np.testing.assert_array_equal(ct.data, reduced.data)
    transposed = sp.csr_array(reduced.T)
    np.testing.assert_array_equal(ct.t_indptr, transposed.indptr)
    np.testing.assert_array_equal(ct.t_indices, transposed.indices)
    np.testing.assert_array_equal(ct.t_data, transposed.data)
    np.testing.assert_array_equal(ct.row_sums, P.sum(axis=1).astype(np.float32))
    np.testing.assert_array_equal(ct.col_sums, transposed.sum(axis=1).astype(np.float32))
