"""The padded gather layout, and the old home of the fast operators (their names still work).

* a **padded gather layout** (:func:`padded_layout`, :class:`PaddedOperator`, ELL: per row the
  column indices and weights padded to a common width, plus the same for ``P^T``), which needs
  only gather, multiply and sum, so it exports to ONNX. It was measured against CSR on this
  machine (``defectfix bench speed``) and is slower, so :func:`fast_operator` picks CSR.

What used to live here moved to the module that owns the idea; the names stay importable from
here: :func:`fast_operator`, :class:`TorchCSROperator` (:mod:`solvers.operators`, products on the
backend chosen in :mod:`solvers.backends`), :class:`ColumnCompaction`, :func:`compact_columns`,
:func:`compact_problem` (:mod:`solvers.compaction`), :class:`SARTKernel` (:mod:`solvers.sart`),
:func:`torch_available` (:mod:`solvers.backends`).
"""

from __future__ import annotations

import numpy as np

from .backends import _torch, torch_available
from .compaction import ColumnCompaction, canonical_csr, compact_columns, compact_problem
from .errors import OperatorError
from .operators import LinearOperator, TorchCSROperator, fast_operator
from .sart import SARTKernel

__all__ = [
    "ColumnCompaction",
    "compact_columns",
    "compact_problem",
    "TorchCSROperator",
    "PaddedOperator",
    "padded_layout",
    "SARTKernel",
    "fast_operator",
    "torch_available",
]


# -------------------------------------------------------------------------- padded gather layout


def padded_layout(matrix, *, dtype=np.float32) -> tuple[np.ndarray, np.ndarray]:
    """The padded gather layout (ELL) of ``matrix``: per row its column indices and weights.

    Parameters
    ----------
    matrix : scipy sparse array or matrix, shape (M, N)
    dtype : numpy dtype, optional
        Dtype of the weights (default float32).

    Returns
    -------
    indices : ndarray of int64, shape (M, K)
        K = the largest number of entries in a row; padding points at column 0 ...
    weights : ndarray, shape (M, K)
        ... with weight 0, so ``(weights[..., None] * x[indices]).sum(1) == P @ x``.

    Notes
    -----
    Gather, multiply and sum only: the layout an ONNX graph (``Gather``, ``Mul``, ``ReduceSum``)
    or a shader evaluates. Padding costs ``M K - nnz`` wasted slots; call it on ``P^T`` too for
    the transpose.
    """
    csr = canonical_csr(matrix, dtype)
    counts = np.diff(csr.indptr)
    width = int(counts.max()) if counts.size else 0
    indices = np.zeros((csr.shape[0], width), dtype=np.int64)
    weights = np.zeros((csr.shape[0], width), dtype=dtype)
    rows = np.repeat(np.arange(csr.shape[0]), counts)
    slot = np.arange(csr.nnz) - np.repeat(csr.indptr[:-1], counts)
    indices[rows, slot] = csr.indices
    weights[rows, slot] = csr.data
    return indices, weights


class PaddedOperator(LinearOperator):
    """``P`` and ``P^T`` in the padded gather layout (:func:`padded_layout`), products in torch.

    The exportable alternative to :class:`TorchCSROperator` (same protocol, float32, compacted
    columns, all channels at once): each product is K gathered multiply-adds over the rows.
    Slower than CSR here (see ``defectfix bench speed``); kept for the measurement and as the
    reference for exported graphs.

    Parameters
    ----------
    matrix : scipy sparse array or matrix, shape (M, N)

    Raises
    ------
    OperatorError
        If torch is not installed or ``matrix`` is not sparse.
    """

    def __init__(self, matrix):
        if not torch_available():
            raise OperatorError("PaddedOperator needs torch (pip install 'defectfix[fast]')")
        torch = _torch()
        self.dtype = np.dtype(np.float32)
        csr, self.compaction = compact_columns(canonical_csr(matrix, self.dtype))
        self.shape = (int(csr.shape[0]), int(self.compaction.n_columns))
        # Column-major slots: slot k of every row is one contiguous gather.
        self._layout = [tuple(torch.from_numpy(np.ascontiguousarray(a.T)) for a in padded_layout(m))
                        for m in (csr, csr.T)]

    def _gather(self, layout, a: np.ndarray) -> np.ndarray:
        torch = _torch()
        indices, weights = layout
        a = torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))
        out = torch.zeros((indices.shape[1], a.shape[1]), dtype=torch.float32)
        for k in range(indices.shape[0]):
            out.addcmul_(a.index_select(0, indices[k]), weights[k][:, None])
        return out.numpy()

    def _matvec(self, x: np.ndarray) -> np.ndarray:
        return self._gather(self._layout[0], self.compaction.restrict(x))

    def _rmatvec(self, y: np.ndarray) -> np.ndarray:
        return self.compaction.expand(self._gather(self._layout[1], y))
