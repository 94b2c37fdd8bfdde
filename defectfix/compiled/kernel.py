"""The sparse products of compiled correction, in one place.

Compiling C_K runs K unclipped SART iterations on many probe columns at once (a product with
``P`` and one with ``P^T`` per iteration); applying it is one sparse product ``C_K e`` per frame.
Both go through this module so that a faster kernel (the native one of ``solvers/_native``) can
replace scipy here without touching the algorithm.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

__all__ = ["ProbeProducts", "correction_product"]


class ProbeProducts:
    """Products with ``P`` and ``P^T`` for probing, on the columns of ``P`` that the eye sees.

    Parameters
    ----------
    matrix : scipy sparse array or matrix, shape (M, N)
        ``P``.
    columns : ndarray of int, shape (n,)
        The columns kept (those with a positive sum: a column the eye never sees never changes
        under SART, since its step ``v_n`` is 0).
    dtype : numpy dtype
        Dtype of the stored coefficients and of the products (float64 for compiling).

    Attributes
    ----------
    forward_matrix : scipy.sparse.csr_array, shape (M, n)
    adjoint_matrix : scipy.sparse.csr_array, shape (n, M)
        ``forward_matrix.T`` stored as CSR, so both products are row-parallel CSR products.
    """

    def __init__(self, matrix, columns: np.ndarray, *, dtype=np.float64):
        forward = sp.csr_array(matrix)[:, columns]
        forward = sp.csr_array(forward, dtype=dtype)
        forward.sum_duplicates()
        forward.sort_indices()
        self.forward_matrix = forward
        self.adjoint_matrix = sp.csr_array(forward.T)
        self.adjoint_matrix.sort_indices()
        self.dtype = np.dtype(dtype)

    @property
    def shape(self) -> tuple:
        return self.forward_matrix.shape

    def forward(self, x: np.ndarray) -> np.ndarray:
        """``P x`` for x of shape (n, Q) -> (M, Q)."""
        return np.asarray(self.forward_matrix @ x)

    def adjoint(self, y: np.ndarray) -> np.ndarray:
        """``P^T y`` for y of shape (M, Q) -> (n, Q)."""
        return np.asarray(self.adjoint_matrix @ y)


def correction_product(matrix: sp.csr_array, error: np.ndarray) -> np.ndarray:
    """``C e``: the compiled operator (R x L CSR) times the defect errors (L,) -> (R,).

    The per-frame product of :meth:`defectfix.compiled.CompiledCorrection.apply`.
    """
    return np.asarray(matrix @ error)
