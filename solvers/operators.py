"""Linear operator protocol used by every solver.

A solver sees only ``shape``, ``dtype``, ``matvec`` and ``rmatvec``, batched over channels: it never
knows what the matrix means. The design follows PyLops (``pylops/linearoperator.py``,
``MatrixMult``, ``pylops/utils/dottest.py``).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .errors import OperatorError

__all__ = [
    "LinearOperator",
    "SparseOperator",
    "aslinearoperator",
    "is_linear_operator",
    "dottest",
]

_FLOAT_DTYPES = (np.dtype(np.float32), np.dtype(np.float64))


def _float_dtype(dtype, *, what: str = "dtype") -> np.dtype:
    try:
        out = np.dtype(dtype)
    except TypeError as exc:
        raise OperatorError(f"{what} must be float32 or float64, got {dtype!r}") from exc
    if out not in _FLOAT_DTYPES:
        raise OperatorError(f"{what} must be float32 or float64, got {out}")
    return out


class LinearOperator:
    """Base class of a linear operator ``P`` of shape (M, N), applied to all channels at once.

    Subclasses set ``shape`` and ``dtype`` and implement ``_matvec`` / ``_rmatvec`` on 2-D
    arrays; the public :meth:`matvec` / :meth:`rmatvec` check shapes and accept 1-D vectors.

    Attributes
    ----------
    shape : tuple of int, (M, N)
        Rows (outputs) and columns (inputs).
    dtype : numpy.dtype
        Dtype of the stored coefficients.

    Notes
    -----
    Outputs are computed in ``numpy.result_type(op.dtype, X.dtype)``: a float32 operator
    applied to float64 data gives float64. Solvers that want all arithmetic in one dtype pass
    arrays of that dtype (and use :meth:`SparseOperator.astype`).
    """

    shape: tuple[int, int]
    dtype: np.dtype

    def _matvec(self, x: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def _rmatvec(self, y: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def matvec(self, x: np.ndarray) -> np.ndarray:
        """Apply ``P``.

        Parameters
        ----------
        x : ndarray, shape (N, C) or (N,)
            One column per channel.

        Returns
        -------
        ndarray, shape (M, C) or (M,)
            ``P @ x``; 1-D in, 1-D out.

        Raises
        ------
        OperatorError
            If ``x`` does not have N rows.
        """
        return self._apply(x, self.shape[1], self._matvec, "matvec")

    def rmatvec(self, y: np.ndarray) -> np.ndarray:
        """Apply the transpose ``P^T``.

        Parameters
        ----------
        y : ndarray, shape (M, C) or (M,)

        Returns
        -------
        ndarray, shape (N, C) or (N,)
            ``P.T @ y``; 1-D in, 1-D out.

        Raises
        ------
        OperatorError
            If ``y`` does not have M rows.
        """
        return self._apply(y, self.shape[0], self._rmatvec, "rmatvec")

    def _apply(self, a, rows: int, fn, name: str) -> np.ndarray:
        a = np.asarray(a)
        if a.ndim not in (1, 2) or a.shape[0] != rows:
            raise OperatorError(
                f"{name} of an operator of shape {self.shape} needs an array of shape "
                f"({rows}, C) or ({rows},), got {a.shape}"
            )
        if a.ndim == 1:
            return fn(a[:, None])[:, 0]
        return fn(a)

    def __repr__(self) -> str:
        return f"<{type(self).__name__} shape={self.shape} dtype={self.dtype}>"


class SparseOperator(LinearOperator):
    """A scipy sparse matrix as a :class:`LinearOperator`.

    The matrix and its transpose are both stored once as CSR, so ``rmatvec`` is a CSR product
    as fast as ``matvec``.

    Parameters
    ----------
    matrix : scipy.sparse array or matrix, shape (M, N)
        Any sparse format; converted to CSR with duplicates summed.
    dtype : {numpy.float32, numpy.float64}, optional
        Dtype of the stored coefficients (default float32).

    Raises
    ------
    OperatorError
        If ``matrix`` is not a 2-D scipy sparse array/matrix, or ``dtype`` is not a float dtype.

    Notes
    -----
    The stored CSR arrays may share memory with ``matrix`` when no conversion is needed;
    do not modify ``matrix`` in place after wrapping it. Memory: about twice the matrix.

    Examples
    --------
    >>> import scipy.sparse as sp
    >>> op = SparseOperator(sp.eye_array(3, format="csr"))
    >>> op.matvec(np.ones((3, 2), np.float32)).shape
    (3, 2)
    """

    def __init__(self, matrix, *, dtype=np.float32):
        if not sp.issparse(matrix):
            raise OperatorError(
                f"SparseOperator needs a scipy sparse array or matrix, got {type(matrix).__name__}"
            )
        if matrix.ndim != 2:
            raise OperatorError(f"SparseOperator needs a 2-D matrix, got shape {matrix.shape}")
        self.dtype = _float_dtype(dtype)
        csr = sp.csr_array(matrix, dtype=self.dtype)
        csr.sum_duplicates()
        self._csr = csr
        self._csr_t = sp.csr_array(csr.T)
        self.shape = (int(csr.shape[0]), int(csr.shape[1]))
        self._astype_cache: dict[np.dtype, SparseOperator] = {self.dtype: self}

    @property
    def matrix(self) -> sp.csr_array:
        """The stored CSR matrix, shape (M, N) (do not modify)."""
        return self._csr

    @property
    def nnz(self) -> int:
        """Number of stored entries."""
        return int(self._csr.nnz)

    def astype(self, dtype) -> "SparseOperator":
        """The same operator with coefficients of ``dtype`` (cached; ``self`` if unchanged)."""
        dtype = _float_dtype(dtype)
        op = self._astype_cache.get(dtype)
        if op is None:
            op = SparseOperator(self._csr, dtype=dtype)
            op._astype_cache = self._astype_cache
            self._astype_cache[dtype] = op
        return op

    def _matvec(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(self._csr @ x)

    def _rmatvec(self, y: np.ndarray) -> np.ndarray:
        return np.asarray(self._csr_t @ y)

    def row_sums(self) -> np.ndarray:
        """Sum of each row, ``sum_n P_mn``.

        Returns
        -------
        ndarray, shape (M,), dtype ``self.dtype``
            Accumulated in float64, then cast.
        """
        return self._csr.sum(axis=1, dtype=np.float64).astype(self.dtype)

    def col_sums(self) -> np.ndarray:
        """Sum of each column, ``sum_m P_mn``.

        Returns
        -------
        ndarray, shape (N,), dtype ``self.dtype``
            Accumulated in float64, then cast.
        """
        return self._csr_t.sum(axis=1, dtype=np.float64).astype(self.dtype)


def is_linear_operator(obj) -> bool:
    """Whether ``obj`` implements the operator protocol (``shape``, ``dtype``, ``matvec``,
    ``rmatvec``)."""
    return (
        not sp.issparse(obj)
        and not isinstance(obj, np.ndarray)
        and all(hasattr(obj, name) for name in ("shape", "dtype", "matvec", "rmatvec"))
    )


def aslinearoperator(obj, *, dtype=None) -> LinearOperator:
    """Wrap ``obj`` as a linear operator.

    Parameters
    ----------
    obj : scipy sparse array/matrix, ndarray of shape (M, N), or operator
        An object that already implements the protocol is returned unchanged.
    dtype : {None, numpy.float32, numpy.float64}, optional
        Coefficient dtype for sparse or dense input. None keeps a float32/float64 input's dtype
        and uses float32 for anything else (integers, booleans).

    Returns
    -------
    LinearOperator
        A :class:`SparseOperator` for sparse or dense input (dense input is converted to CSR).

    Raises
    ------
    OperatorError
        If ``obj`` is none of the accepted kinds or is not 2-D.
    """
    if is_linear_operator(obj):
        shape = tuple(obj.shape)
        if len(shape) != 2:
            raise OperatorError(f"an operator must have a 2-D shape, got {shape}")
        return obj
    if sp.issparse(obj):
        matrix = obj
    elif isinstance(obj, np.ndarray) or isinstance(obj, (list, tuple)):
        arr = np.asarray(obj)
        if arr.ndim != 2:
            raise OperatorError(f"a dense matrix must be 2-D, got shape {arr.shape}")
        if not (np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_):
            raise OperatorError(f"a dense matrix must be numeric, got dtype {arr.dtype}")
        matrix = sp.csr_array(arr)
    else:
        raise OperatorError(
            "expected a scipy sparse matrix, a 2-D numpy array or an object with shape, dtype, "
            f"matvec and rmatvec; got {type(obj).__name__}"
        )
    if dtype is None:
        dtype = matrix.dtype if np.dtype(matrix.dtype) in _FLOAT_DTYPES else np.float32
    return SparseOperator(matrix, dtype=dtype)


def dottest(op, *, channels: int = 3, rtol: float | None = None, rng=None,
            raise_error: bool = True) -> bool:
    """Dot test: check ``<P u, v> == <u, P^T v>`` for random ``u``, ``v``.

    Parameters
    ----------
    op : operator
        Anything :func:`aslinearoperator` accepts.
    channels : int, optional
        Number of columns C of the random arrays (default 3).
    rtol : float, optional
        Relative tolerance; default 1e-4 for a float32 operator, 1e-10 for float64.
    rng : numpy.random.Generator or int, optional
        Source of the random arrays.
    raise_error : bool, optional
        Raise :class:`AssertionError` on failure (default) instead of returning False.

    Returns
    -------
    bool
        Whether the test passed.

    References
    ----------
    PyLops, ``pylops/utils/dottest.py``.
    """
    op = aslinearoperator(op)
    m, n = op.shape
    dtype = np.dtype(op.dtype)
    if rtol is None:
        rtol = 1e-4 if dtype == np.float32 else 1e-10
    rng = np.random.default_rng(rng)
    u = rng.standard_normal((n, channels)).astype(dtype)
    v = rng.standard_normal((m, channels)).astype(dtype)
    pu = np.asarray(op.matvec(u), dtype=np.float64)
    ptv = np.asarray(op.rmatvec(v), dtype=np.float64)
    lhs = float(np.sum(pu * v.astype(np.float64)))
    rhs = float(np.sum(u.astype(np.float64) * ptv))
    # Scale by the norms so that a near-zero inner product does not make the test vacuous.
    scale = max(float(np.linalg.norm(pu) * np.linalg.norm(v)), np.finfo(np.float64).tiny)
    passed = abs(lhs - rhs) <= rtol * scale
    if not passed and raise_error:
        raise AssertionError(f"dot test failed: <P u, v> = {lhs!r}, <u, P^T v> = {rhs!r}")
    return bool(passed)
