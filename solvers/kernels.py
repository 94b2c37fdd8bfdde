"""Fast operators for the products every solver needs: ``P X`` and ``P^T Y`` on all channels.

One SART iteration (eq. S.5) and the gradient ``P^T (P m - r)`` that the other solvers share cost
one product with ``P`` and one with ``P^T``; everything else is elementwise work on vectors that
are small beside ``P``. This module makes those two products fast:

* **column compaction** (:func:`compact_columns`, :class:`ColumnCompaction`): only columns that
  some row reaches are variables (most of a panel is invisible from one pupil position). A
  column that no row reaches has a zero gradient and a zero SART weight, so dropping it changes
  no iterate; :meth:`ColumnCompaction.expand` maps a compact result back;
* **one pass for all channels**, float32, on all cores: :class:`TorchCSROperator` stores ``P``
  and ``P^T`` once each as CSR and multiplies with torch's (MKL) sparse-dense product, writing
  straight into NumPy arrays (no copies);
* a **padded gather layout** (:func:`padded_layout`, :class:`PaddedOperator`, ELL: per row the
  column indices and weights padded to a common width, plus the same for ``P^T``), which needs
  only gather, multiply and sum, so it exports to ONNX. It was measured against CSR on this
  machine (``defectfix bench speed``) and is slower, so :func:`fast_operator` picks CSR.

:func:`fast_operator` is the entry point: the torch operator when torch imports, else the scipy
:class:`~solvers.SparseOperator` with a log line saying so. :func:`compact_problem` restricts a
:class:`~solvers.Problem` to the reached columns.

The transposes, the compaction and the row / column sums are computed once per operator; pass
one operator to every problem that shares ``P`` (SART caches its weights per operator too).

Threads: torch's OpenMP threads spin while they wait for each other, which on a machine shared
with other processes makes a 2-thread product several times slower than a 1-thread one (measured:
96 ms against 19 ms at load 10 on 2 cores). Importing this module before torch therefore sets
``OMP_WAIT_POLICY=PASSIVE`` unless the environment already chooses one; the cost when the machine
is idle is a futex wake-up per product, microseconds against milliseconds.
"""

from __future__ import annotations

import logging
import os
import sys
import warnings
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .errors import OperatorError
from .operators import LinearOperator, SparseOperator, _float_dtype
from .problem import Problem
from .projection import project
from .sart import sart_weights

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

logger = logging.getLogger(__name__)

if "torch" not in sys.modules:  # read once, when torch's OpenMP runtime loads (module doc)
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

_BACKENDS = ("auto", "torch", "scipy")


def torch_available() -> bool:
    """Whether torch imports (the optional ``fast`` extra)."""
    try:
        import torch  # noqa: F401
    except ImportError:
        return False
    return True


def _canonical_csr(matrix, dtype) -> sp.csr_array:
    """``matrix`` as canonical CSR of ``dtype`` (sorted indices, no duplicates); no copy when it
    already is one."""
    if not sp.issparse(matrix):
        raise OperatorError(f"expected a scipy sparse array or matrix, got {type(matrix).__name__}")
    if matrix.ndim != 2:
        raise OperatorError(f"expected a 2-D matrix, got shape {matrix.shape}")
    csr = sp.csr_array(matrix, dtype=dtype, copy=False)
    if not csr.has_canonical_format:
        csr = csr.copy()  # its arrays may be the caller's: never sum duplicates in place
        csr.sum_duplicates()
    return csr


# ------------------------------------------------------------------------------------ compaction


@dataclass(frozen=True)
class ColumnCompaction:
    """Which columns of an (M, N) matrix some row reaches, and the maps between the two index sets.

    Attributes
    ----------
    columns : ndarray of int64, shape (N_used,)
        Original index of every kept column, ascending.
    n_columns : int
        N, the number of columns before compaction.

    Examples
    --------
    >>> import scipy.sparse as sp
    >>> matrix, compaction = compact_columns(sp.csr_array([[0, 2, 0], [0, 0, 0]]))
    >>> compaction.columns.tolist(), matrix.shape
    ([1], (2, 1))
    >>> compaction.expand(np.array([[5.0]]), fill=-1.0).ravel().tolist()
    [-1.0, 5.0, -1.0]
    """

    columns: np.ndarray
    n_columns: int

    @property
    def n_used(self) -> int:
        """N_used, the number of kept columns."""
        return int(self.columns.size)

    @property
    def is_identity(self) -> bool:
        """True when every column is kept (the maps are the identity)."""
        return self.n_used == self.n_columns

    def restrict(self, a) -> np.ndarray:
        """Rows ``columns`` of ``a`` (shape (N, ...) -> (N_used, ...)); ``a`` itself if nothing is
        dropped. Scalars are returned as they are."""
        a = np.asarray(a)
        if a.ndim == 0 or self.is_identity:
            return a
        if a.shape[0] != self.n_columns:
            raise OperatorError(f"expected an array with {self.n_columns} rows, got shape {a.shape}")
        return np.take(a, self.columns, axis=0)

    def expand(self, a, *, fill=0.0) -> np.ndarray:
        """Inverse of :meth:`restrict`: an (N, ...) array with ``a`` at ``columns``.

        Parameters
        ----------
        a : ndarray, shape (N_used, ...)
        fill : float or ndarray broadcastable to (N, ...)
            Values of the dropped rows (e.g. the start panel, so unreached pixels keep it).

        Returns
        -------
        ndarray, shape (N, ...)
            A new array of ``a``'s dtype.
        """
        a = np.asarray(a)
        if a.shape[:1] != (self.n_used,):
            raise OperatorError(f"expected an array with {self.n_used} rows, got shape {a.shape}")
        out = np.empty((self.n_columns,) + a.shape[1:], dtype=a.dtype)
        out[...] = fill
        out[self.columns] = a
        return out


def compact_columns(matrix) -> tuple[sp.csr_array, ColumnCompaction]:
    """Drop the columns of ``matrix`` that no row reaches (all-zero columns).

    Parameters
    ----------
    matrix : scipy sparse array or matrix, shape (M, N)

    Returns
    -------
    compacted : scipy.sparse.csr_array, shape (M, N_used)
        Same dtype. Shares ``data`` and ``indptr`` with the canonical CSR form of ``matrix``
        (only the column indices are new), so it costs 4 bytes per entry.
    compaction : ColumnCompaction

    Notes
    -----
    An explicitly stored zero counts as reaching its column (it is rare and harmless).
    """
    csr = _canonical_csr(matrix, matrix.dtype)
    m, n = csr.shape
    reached = np.bincount(csr.indices, minlength=n) > 0
    columns = np.flatnonzero(reached)
    compaction = ColumnCompaction(columns=columns, n_columns=int(n))
    if compaction.is_identity:
        return csr, compaction
    remap = np.cumsum(reached, dtype=csr.indices.dtype) - 1  # old column -> new column
    compacted = sp.csr_array((csr.data, remap[csr.indices], csr.indptr), shape=(m, columns.size),
                             copy=False)
    compacted.has_sorted_indices = True
    compacted.has_canonical_format = True
    return compacted, compaction


def compact_problem(problem: Problem, *, backend: str = "auto") -> tuple[Problem, ColumnCompaction]:
    """``problem`` restricted to the columns that some row of ``P`` reaches.

    Parameters
    ----------
    problem : Problem
        Its operator must expose its sparse matrix (``.matrix``), as :class:`SparseOperator` and
        :class:`TorchCSROperator` do; a :class:`TorchCSROperator` reuses its compaction.
    backend : {'auto', 'torch', 'scipy'}
        Operator of the compact problem (see :func:`fast_operator`).

    Returns
    -------
    compact : Problem
        Same target; fixed mask, values and array bounds restricted to the kept columns.
    compaction : ColumnCompaction
        ``compaction.expand(result.x, fill=x0)`` maps a solution back (dropped pixels keep
        ``x0``; they do not change the retinal image).

    Notes
    -----
    Every solver of this package gives the same iterates on the kept columns as on the full
    problem: a dropped column has zero gradient and zero SART weight ``v``, so it only ever holds
    its projected start.
    """
    op = problem.operator
    compacted = getattr(op, "compacted", None)
    if callable(compacted):
        compact_op, compaction = compacted()
    else:
        matrix = getattr(op, "matrix", None)
        if matrix is None or not sp.issparse(matrix):
            raise OperatorError(
                f"compact_problem needs an operator that exposes its sparse matrix, got {op!r}"
            )
        csr, compaction = compact_columns(matrix)
        compact_op = fast_operator(csr, dtype=op.dtype, backend=backend)

    def restrict(a):
        return compaction.restrict(a) if np.ndim(a) == 2 and np.shape(a)[0] == op.shape[1] else a

    compact = Problem(compact_op, problem.target, compaction.restrict(problem.fixed_mask),
                      compaction.restrict(problem.fixed_values), restrict(problem.lower),
                      restrict(problem.upper))
    return compact, compaction


# ------------------------------------------------------------------------------- torch operator


def _torch():
    import torch

    return torch


def _torch_csr(csr: sp.csr_array):
    """A torch CSR tensor sharing ``csr``'s arrays (int32 indices when they fit: MKL's LP64)."""
    torch = _torch()
    indptr, indices = csr.indptr, csr.indices
    if indptr.dtype != indices.dtype:
        common = np.promote_types(indptr.dtype, indices.dtype)
        indptr, indices = indptr.astype(common), indices.astype(common)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*[Ss]parse CSR tensor support is in beta.*")
        return torch.sparse_csr_tensor(torch.from_numpy(indptr), torch.from_numpy(indices),
                                       torch.from_numpy(csr.data), size=csr.shape,
                                       check_invariants=False)


class TorchCSROperator(LinearOperator):
    """``P`` for the solvers: compacted columns, CSR ``P`` and ``P^T``, torch's threaded products.

    Parameters
    ----------
    matrix : scipy sparse array or matrix, shape (M, N)
        Converted to canonical CSR of ``dtype`` (no copy when it already is one).
    dtype : {numpy.float32, numpy.float64}, optional
        Coefficient dtype (default float32).
    compact : bool, optional
        Store only the reached columns (default True). The operator keeps its (M, N) shape:
        ``matvec`` reads rows ``columns`` of ``x`` and ``rmatvec`` writes zeros elsewhere. Use
        :meth:`compacted` (or :func:`compact_problem`) to solve on the reached columns only.

    Raises
    ------
    OperatorError
        If ``matrix`` is not a 2-D scipy sparse matrix, or torch is not installed.

    Notes
    -----
    Products of float32 arrays run in torch (``torch.mm`` of a CSR tensor by a dense row-major
    (n, C) array, MKL on x86, all cores, one pass over ``P`` for all C channels) and write into
    a NumPy array without copies. Other dtypes use scipy on the same arrays, in
    ``numpy.result_type(op.dtype, X.dtype)``, as :class:`~solvers.LinearOperator` promises.

    Memory: the compacted ``P`` shares values and row pointers with ``matrix`` (4 new bytes per
    entry for the column indices, none without compaction) and ``P^T`` is a full CSR copy (8
    bytes per entry), so about 1.25x ``P`` plus ``P^T`` in all, counting ``matrix``.

    Examples
    --------
    >>> import scipy.sparse as sp
    >>> op = TorchCSROperator(sp.csr_array([[0.5, 0, 0.5], [0, 0, 1]]))  # doctest: +SKIP
    >>> op.matvec(np.ones((3, 3), np.float32))[:, 0].tolist()  # doctest: +SKIP
    [1.0, 1.0]
    """

    def __init__(self, matrix, *, dtype=np.float32, compact: bool = True):
        if not torch_available():
            raise OperatorError("TorchCSROperator needs torch (pip install 'defectfix[fast]')")
        self.dtype = _float_dtype(dtype)
        csr = _canonical_csr(matrix, self.dtype)
        self._full = csr
        if compact:
            self._csr, self.compaction = compact_columns(csr)
        else:
            self._csr, self.compaction = csr, ColumnCompaction(np.arange(csr.shape[1]), csr.shape[1])
        self._csr_t = sp.csr_array(self._csr.T)  # transposes to CSR once: rmatvec is a CSR product
        self._t = _torch_csr(self._csr)
        self._t_t = _torch_csr(self._csr_t)
        self.shape = (int(csr.shape[0]), int(csr.shape[1]))
        self._astype_cache: dict = {self.dtype: self}
        self._compacted = None

    @classmethod
    def _wrap(cls, full, csr, csr_t, t, t_t, compaction, dtype):
        op = cls.__new__(cls)
        op.dtype, op._full, op._csr, op._csr_t = dtype, full, csr, csr_t
        op._t, op._t_t, op.compaction = t, t_t, compaction
        op.shape = (int(full.shape[0]), int(full.shape[1]))
        op._astype_cache = {dtype: op}
        op._compacted = None
        return op

    # ------------------------------------------------------------------ properties

    @property
    def matrix(self) -> sp.csr_array:
        """``P`` as canonical CSR, shape (M, N) (do not modify)."""
        return self._full

    @property
    def nnz(self) -> int:
        """Number of stored entries."""
        return int(self._csr.nnz)

    @property
    def nbytes(self) -> int:
        """Bytes of the stored ``P`` and ``P^T`` (values, indices, row pointers)."""
        return sum(a.nbytes for m in (self._csr, self._csr_t) for a in (m.data, m.indices, m.indptr))

    def compacted(self) -> tuple["TorchCSROperator", ColumnCompaction]:
        """The operator on the reached columns only, shape (M, N_used), sharing every array,
        and the compaction that maps its columns back (cached)."""
        if self._compacted is None:
            if self.compaction.is_identity:
                op = self
            else:
                op = self._wrap(self._csr, self._csr, self._csr_t, self._t, self._t_t,
                                ColumnCompaction(np.arange(self._csr.shape[1]), self._csr.shape[1]),
                                self.dtype)
            self._compacted = (op, self.compaction)
        return self._compacted

    def astype(self, dtype) -> "TorchCSROperator":
        """The same operator with coefficients of ``dtype`` (cached; ``self`` if unchanged)."""
        dtype = _float_dtype(dtype)
        op = self._astype_cache.get(dtype)
        if op is None:
            csr = self._csr.astype(dtype)
            csr_t = self._csr_t.astype(dtype)
            full = csr if self.compaction.is_identity else self._full.astype(dtype)
            op = self._wrap(full, csr, csr_t, _torch_csr(csr), _torch_csr(csr_t), self.compaction,
                            dtype)
            op._astype_cache = self._astype_cache
            self._astype_cache[dtype] = op
        return op

    # ------------------------------------------------------------------ products

    def _product(self, matrix, tensor, a: np.ndarray) -> np.ndarray:
        if a.dtype == self.dtype:
            torch = _torch()
            a = np.ascontiguousarray(a)
            out = np.empty((matrix.shape[0], a.shape[1]), dtype=self.dtype)
            torch.mm(tensor, torch.from_numpy(a), out=torch.from_numpy(out))
            return out
        dtype = np.result_type(self.dtype, a.dtype)
        return np.asarray(matrix @ a.astype(dtype, copy=False), dtype=dtype)

    def _matvec(self, x: np.ndarray) -> np.ndarray:
        return self._product(self._csr, self._t, self.compaction.restrict(x))

    def _rmatvec(self, y: np.ndarray) -> np.ndarray:
        out = self._product(self._csr_t, self._t_t, y)
        return out if self.compaction.is_identity else self.compaction.expand(out)

    def row_sums(self) -> np.ndarray:
        """Sum of each row, shape (M,), accumulated in float64 and cast to ``dtype``."""
        return self._csr.sum(axis=1, dtype=np.float64).astype(self.dtype)

    def col_sums(self) -> np.ndarray:
        """Sum of each column, shape (N,) (0 for dropped columns), float64 accumulation."""
        sums = self._csr_t.sum(axis=1, dtype=np.float64).astype(self.dtype)
        return sums if self.compaction.is_identity else self.compaction.expand(sums)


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
    csr = _canonical_csr(matrix, dtype)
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
        csr, self.compaction = compact_columns(_canonical_csr(matrix, self.dtype))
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


# ------------------------------------------------------------------------------ fused SART step


class SARTKernel:
    """SART iterations (eq. S.5, S.6) fused in place on torch's threads; and the gradient.

    What :class:`~solvers.SART` does per iteration with ``weights='full'``, without its
    bookkeeping (history, objective, change, copies): one product with ``P``, one with ``P^T``
    and four elementwise passes, all in place on preallocated float32 buffers. For benchmarks and
    for callers that run a fixed number of iterations; the solver API stays :class:`SART`.

    Parameters
    ----------
    problem : Problem
        Its operator must be a float32 :class:`TorchCSROperator`. A full-width problem is
        compacted first (:func:`compact_problem`); the kernel works on the reached columns.
    relaxation : float, optional
        ``lambda`` in (0, 2) (default 1, the seed's eq. S.5).

    Attributes
    ----------
    problem : Problem
        The compact problem the kernel iterates on, shape (M, N_used).
    compaction : ColumnCompaction
        Maps its columns back to the original problem.

    Raises
    ------
    OperatorError
        If the operator is not a float32 :class:`TorchCSROperator`, or ``relaxation`` is out of
        range.

    Notes
    -----
    One :meth:`step`, in place on ``x`` (N_used, C)::

        y = w o (P x - r);  x -= lambda v o (P^T y);  x = clip(x, lower, upper);  x[D] = d

    with the cached weights of :func:`~solvers.sart.sart_weights`. The iterates equal those of
    :class:`~solvers.SART` to float32 rounding (``tests/test_kernels.py``).

    Examples
    --------
    >>> kernel = SARTKernel(problem)  # doctest: +SKIP
    >>> x = kernel.start(x0)  # doctest: +SKIP
    >>> for _ in range(30):  # doctest: +SKIP
    ...     kernel.step(x)
    >>> panel = kernel.solution(x)  # doctest: +SKIP
    """

    def __init__(self, problem: Problem, *, relaxation: float = 1.0):
        if not 0.0 < float(relaxation) < 2.0:
            raise OperatorError(f"relaxation must lie in (0, 2), got {relaxation!r}")
        op = problem.operator
        if not isinstance(op, TorchCSROperator) or op.dtype != np.float32:
            raise OperatorError(f"SARTKernel needs a float32 TorchCSROperator, got {op!r}")
        self._full_problem = problem
        if op.compaction.is_identity:
            self.problem, self.compaction = problem, op.compaction
        else:
            self.problem, self.compaction = compact_problem(problem)
        torch = _torch()
        op = self.problem.operator
        m, n = op.shape
        c = self.problem.n_channels
        w, v = sart_weights(op, dtype=np.float32)
        self._P, self._PT = op._t, op._t_t
        self._w = torch.from_numpy(np.array(w))
        self._step = torch.from_numpy(np.array(float(relaxation) * v, dtype=np.float32))
        self._r = torch.from_numpy(self.problem.target.astype(np.float32))
        self._neg_wr = -(self._w * self._r)  # w o (P x - r) = (P x) o w + (-w o r): one pass
        self._y = torch.empty((m, c), dtype=torch.float32)
        self._g = torch.empty((n, c), dtype=torch.float32)
        self._lower, self._upper = (self._bound(b) for b in self.problem.bounds)
        fixed = np.flatnonzero(self.problem.fixed_mask)
        self._fixed = torch.from_numpy(fixed)
        self._fixed_values = torch.from_numpy(
            self.problem.fixed_values.reshape(-1)[fixed].astype(np.float32))

    @staticmethod
    def _bound(b):
        return float(b) if np.ndim(b) == 0 else _torch().from_numpy(np.asarray(b, np.float32))

    def start(self, x0=None) -> np.ndarray:
        """A feasible float32 start (N_used, C): ``x0`` (N, C) of the original problem (default
        zeros), clamped and fixed as :meth:`SART.init_state` does, restricted to the kernel's
        columns. The projected full start is kept for :meth:`solution`."""
        n, c = self._full_problem.x_shape
        x0 = np.zeros((n, c), np.float32) if x0 is None else np.asarray(x0).reshape(n, c)
        self._x0 = project(np.array(x0, dtype=np.float32), self._full_problem)
        return np.ascontiguousarray(self.compaction.restrict(self._x0))

    def _project(self, xt) -> None:
        torch = _torch()
        torch.clamp(xt, self._lower, self._upper, out=xt)
        xt.view(-1).index_copy_(0, self._fixed, self._fixed_values)

    def step(self, x: np.ndarray) -> np.ndarray:
        """One iteration in place on ``x`` (float32, C-contiguous, (N_used, C)); returns ``x``."""
        torch = _torch()
        xt = torch.from_numpy(x)
        y, g = self._y, self._g
        torch.mm(self._P, xt, out=y)
        torch.addcmul(self._neg_wr, y, self._w, out=y)
        torch.mm(self._PT, y, out=g)
        xt.addcmul_(g, self._step, value=-1.0)
        self._project(xt)
        return x

    def gradient(self, x: np.ndarray) -> np.ndarray:
        """``P^T (P x - r)`` of the compact problem, shape (N_used, C), float32 (a new array)."""
        torch = _torch()
        y = torch.mm(self._P, torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32)))
        out = np.empty(self._g.shape, dtype=np.float32)
        torch.mm(self._PT, y.sub_(self._r), out=torch.from_numpy(out))
        return out

    def solution(self, x: np.ndarray) -> np.ndarray:
        """``x`` mapped back to the original problem's (N, C), a new array; dropped columns hold
        the projected start of the last :meth:`start` (what :class:`~solvers.SART` leaves there)."""
        if self.compaction.is_identity:
            return np.array(x)
        fill = self._x0 if hasattr(self, "_x0") else 0.0
        return self.compaction.expand(np.asarray(x), fill=fill)


# ---------------------------------------------------------------------------------- entry point

_FALLBACK_LOGGED = False


def fast_operator(matrix, *, dtype=np.float32, backend: str = "auto") -> LinearOperator:
    """The fastest available operator for a sparse ``matrix``.

    Parameters
    ----------
    matrix : scipy sparse array or matrix, shape (M, N)
    dtype : {numpy.float32, numpy.float64}, optional
    backend : {'auto', 'torch', 'scipy'}
        'auto' (default): :class:`TorchCSROperator` when torch imports, else
        :class:`~solvers.SparseOperator` (logged once at INFO). 'torch' raises without torch.

    Returns
    -------
    LinearOperator

    Raises
    ------
    OperatorError
        Unknown ``backend``, or 'torch' without torch.
    """
    global _FALLBACK_LOGGED
    if backend not in _BACKENDS:
        raise OperatorError(f"backend must be one of {_BACKENDS}, got {backend!r}")
    if backend == "torch" or (backend == "auto" and torch_available()):
        return TorchCSROperator(matrix, dtype=dtype)
    if backend == "auto" and not _FALLBACK_LOGGED:
        logger.info("torch is not installed: using the scipy sparse kernel "
                    "(pip install 'defectfix[fast]' for the fast one)")
        _FALLBACK_LOGGED = True
    return SparseOperator(matrix, dtype=dtype)
