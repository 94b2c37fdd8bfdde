"""The sparse products of compiled correction, in one place.

Compiling C_K runs K unclipped SART iterations on many probe columns at once (a product with
``P`` and one with ``P^T`` per iteration); applying it is one sparse product ``C_K e`` per frame.
Both go through this module, so the algorithm does not know which kernel runs them.

* Applying (:class:`CorrectionKernel`, per frame): a float32 :class:`solvers.SparseOperator`, whose
  backend the solvers choose (:func:`solvers.backends.select_backend`: the native C kernel of
  :mod:`solvers.native` where it is built, else torch, else scipy; ``SOLVERS_BACKEND`` overrides).
  Where no solvers operator can be made, scipy's product.
* Compiling (:class:`ProbeProducts`): scipy in float64. The native kernel computes in float32
  only, and the probes of 30 iterations are kept in float64 so that the compiled operator equals
  K SART iterations to 1e-5 before it is rounded to float32 once (compiling is once per panel,
  seconds at 10x class IV: docs/compiled.md).
"""

from __future__ import annotations

import logging

import numpy as np
import scipy.sparse as sp

__all__ = ["ProbeProducts", "CorrectionKernel", "correction_product"]

log = logging.getLogger(__name__)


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


class CorrectionKernel:
    """The per-frame product ``C e`` of a compiled operator, on the solvers' product backend.

    Parameters
    ----------
    matrix : scipy.sparse.csr_array, shape (R, L), float32
        The compiled operator.
    backend : str, optional
        A solvers backend name ('native', 'torch', 'scipy'); default the solvers' choice.

    Attributes
    ----------
    backend : str
        Who computes the product ('native', 'torch', 'scipy').
    """

    def __init__(self, matrix, *, backend: str | None = None):
        import solvers

        self.matrix = matrix
        self._operator = None
        self.backend = "scipy"
        if matrix.shape[0] and matrix.shape[1]:
            try:
                self._operator = solvers.SparseOperator(matrix, dtype=np.float32, backend=backend)
                self.backend = self._operator.backend
            except solvers.OperatorError as exc:  # e.g. a size the native kernel's int32 cannot hold
                if backend is not None:
                    raise
                log.info("compiled correction product on scipy: %s", exc)

    def __call__(self, error: np.ndarray) -> np.ndarray:
        """``C e`` for e of shape (L,) -> (R,), float32."""
        if self._operator is None:
            return np.asarray(self.matrix @ error, dtype=np.float32)
        return self._operator.matvec(np.asarray(error, dtype=np.float32))


def correction_product(matrix: sp.csr_array, error: np.ndarray) -> np.ndarray:
    """``C e``: the compiled operator (R x L CSR) times the defect errors (L,) -> (R,), in scipy.

    The reference of :class:`CorrectionKernel` (one product, no set-up).
    """
    return np.asarray(matrix @ error)
