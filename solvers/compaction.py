"""Column compaction: solve on the columns of ``P`` that some row reaches, and map back.

A column of ``P`` that is all zero (a panel pixel no retinal sample sees; four fifths of the
prototype's panel for one pupil) has a zero gradient and a zero SART weight, so every solver
leaves it at its projected start. Solving on the other columns and putting them back gives the
same iterates for a fraction of the work on every vector. This module is the one place that
knows how:

- :class:`ColumnCompaction` and :func:`compact_columns`: which columns a sparse matrix reaches,
  the matrix restricted to them, and the maps between the two index sets;
- :func:`coupled_columns`: the reduced operator of an operator (its own ``compacted()``,
  cached per operator);
- :class:`Subproblem`: eq. S.4 restricted to those columns around a start point, with the map
  back to the full panel; the run loop of every solver (:mod:`solvers.base`) iterates on it;
- :func:`compact_problem`: the restricted :class:`~solvers.Problem` and its compaction, for
  callers that iterate by hand.

It imports nothing else of :mod:`solvers` (the operators import it): problems restrict
themselves (:meth:`~solvers.Problem.restrict_columns`).
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np
import scipy.sparse as sp

from .errors import OperatorError

__all__ = [
    "ColumnCompaction",
    "Subproblem",
    "canonical_csr",
    "compact_columns",
    "compact_problem",
    "coupled_columns",
    "sqnorm",
]

_FLOATS = (np.dtype(np.float32), np.dtype(np.float64))

#: Bytes a solve keeps per column of P that compaction drops (four padded float32 vectors).
SPARED_BYTES_PER_COLUMN = 64
#: Below this a compaction's copy of the column indices is made whatever it spares.
COPY_ALWAYS_BYTES = 32 * 2**20

# operator -> (columns or None, reduced operator, dropped columns or None); entries vanish with
# their operator.
_COLUMN_CACHE: "weakref.WeakKeyDictionary[Any, tuple]" = weakref.WeakKeyDictionary()
# problem -> (reduced operator, restricted problem): a problem solved again (new start, other
# solver) is restricted once.
_RESTRICTED_CACHE: "weakref.WeakKeyDictionary[Any, tuple]" = weakref.WeakKeyDictionary()


def canonical_csr(matrix, dtype) -> sp.csr_array:
    """``matrix`` as canonical CSR of ``dtype`` (sorted indices, no duplicates).

    No copy when it already is one; the caller's arrays are never changed (duplicates are
    summed on a copy).

    Raises
    ------
    OperatorError
        If ``matrix`` is not a 2-D scipy sparse array or matrix.
    """
    if not sp.issparse(matrix):
        raise OperatorError(f"expected a scipy sparse array or matrix, got {type(matrix).__name__}")
    if matrix.ndim != 2:
        raise OperatorError(f"expected a 2-D matrix, got shape {matrix.shape}")
    csr = sp.csr_array(matrix, dtype=dtype, copy=False)
    if not csr.has_canonical_format:
        csr = csr.copy()  # its arrays may be the caller's: never sum duplicates in place
        csr.sum_duplicates()
    return csr


# ------------------------------------------------------------------------------ index maps


@dataclass(frozen=True)
class ColumnCompaction:
    """Which columns of an (M, N) matrix some row reaches, and the maps between the index sets.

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

    @classmethod
    def identity(cls, n_columns: int) -> "ColumnCompaction":
        """The compaction that keeps all ``n_columns`` columns."""
        return cls(np.arange(int(n_columns)), int(n_columns))

    @classmethod
    def of(cls, csr: sp.csr_array) -> "ColumnCompaction":
        """The columns that some stored entry of ``csr`` reaches (an explicit zero counts)."""
        n = int(csr.shape[1])
        return cls(np.flatnonzero(np.bincount(csr.indices, minlength=n) > 0), n)

    @classmethod
    def for_solving(cls, csr: sp.csr_array) -> "ColumnCompaction":
        """The compaction a solver should iterate on: :meth:`of` ``csr``, unless it costs more
        memory than it spares (then every column is kept).

        Compacting copies the column indices (:meth:`compact`, ``indices.itemsize`` bytes per
        entry) to spare the vectors of the dropped columns (about :data:`SPARED_BYTES_PER_COLUMN`
        per dropped column: a solve's padded iterate, previous iterate, fixed values and start).
        Where the copy is both over :data:`COPY_ALWAYS_BYTES` and more than it spares (an eye box
        of many pupils reaches most of the panel: 57 M entries, 230 MB of indices, to drop 40 %
        of 0.9 M columns), the solvers iterate on all columns; the unreached ones have a zero
        gradient and weight and keep their start, so the iterates are the same.
        """
        compaction = cls.of(csr)
        copy = int(csr.nnz) * csr.indices.itemsize
        spared = (compaction.n_columns - compaction.n_used) * SPARED_BYTES_PER_COLUMN
        if copy > max(COPY_ALWAYS_BYTES, spared):
            return cls.identity(compaction.n_columns)
        return compaction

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
            raise OperatorError(
                f"expected an array with {self.n_columns} rows, got shape {a.shape}")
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
        _put_rows(out, self.columns, a)
        return out

    def compact(self, csr: sp.csr_array) -> sp.csr_array:
        """``csr[:, columns]`` for the canonical CSR this compaction was made from.

        Shares ``data`` and ``indptr`` with ``csr`` (only the column indices are new, 4 bytes
        per entry); ``csr`` itself when nothing is dropped.
        """
        if self.is_identity:
            return csr
        reached = np.zeros(self.n_columns, dtype=bool)
        reached[self.columns] = True
        remap = np.cumsum(reached, dtype=csr.indices.dtype) - 1  # old column -> new column
        out = sp.csr_array((csr.data, remap[csr.indices], csr.indptr),
                           shape=(csr.shape[0], self.n_used), copy=False)
        out.has_sorted_indices = True
        out.has_canonical_format = True
        return out

    def compact_rows(self, csr_t: sp.csr_array) -> sp.csr_array:
        """``csr_t[columns]`` for the transpose (N, M) of the matrix this compaction was made from.

        The dropped rows are empty, so the result shares ``data`` and ``indices`` with
        ``csr_t`` and only has a new ``indptr``.
        """
        if self.is_identity:
            return csr_t
        indptr = csr_t.indptr[np.append(self.columns, self.n_columns)]
        out = sp.csr_array((csr_t.data, csr_t.indices, indptr),
                           shape=(self.n_used, csr_t.shape[1]), copy=False)
        out.has_sorted_indices = True
        out.has_canonical_format = True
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
    csr = canonical_csr(matrix, matrix.dtype)
    compaction = ColumnCompaction.of(csr)
    return compaction.compact(csr), compaction


# ------------------------------------------------------------------------------ operators


def coupled_columns(operator):
    """Columns of ``P`` with an entry, and ``P`` restricted to them (cached per operator).

    Parameters
    ----------
    operator : LinearOperator
        An operator with ``compacted() -> (reduced, ColumnCompaction)`` (every
        :class:`~solvers.SparseOperator`) is compacted; any other is used whole.

    Returns
    -------
    columns : ndarray of int or None
        Sorted column indices; None when every column is coupled or the operator cannot be
        compacted (then nothing is dropped).
    reduced : LinearOperator
        ``P[:, columns]`` in the operator's dtype and backend (``operator`` itself when
        ``columns`` is None).
    """
    return _coupled(operator)[:2]


def _coupled(operator) -> tuple:
    """:func:`coupled_columns` and the dropped columns (ascending, or None), cached."""
    try:
        return _COLUMN_CACHE[operator]
    except (KeyError, TypeError):
        pass
    columns, reduced, dropped = None, operator, None
    compacted = getattr(operator, "compacted", None)
    if callable(compacted):
        op, compaction = compacted()
        if not compaction.is_identity:
            columns, reduced = compaction.columns, op
            keep = np.ones(compaction.n_columns, dtype=bool)
            keep[columns] = False
            dropped = np.flatnonzero(keep)
    entry = (columns, reduced, dropped)
    try:
        _COLUMN_CACHE[operator] = entry
    except TypeError:  # not weak-referenceable: do not cache
        pass
    return entry


# ------------------------------------------------------------------------------ problems


def _restricted_problem(problem, columns, reduced):
    """``problem`` on the columns ``columns`` of P, with ``reduced`` as its operator
    (:meth:`~solvers.Problem.restrict_columns`: nothing it already checked is checked again)."""
    return problem.restrict_columns(columns, reduced)


# ------------------------------------------------------------------------------ row moves


def _row_records(a: np.ndarray) -> np.ndarray | None:
    """A 1-D view of ``a`` with one opaque element per row (shape (N,)), or None where ``a`` is
    not C-contiguous, has empty rows or holds objects.

    NumPy moves a row of such a view with one copy, where it moves the rows of ``a`` itself
    element by element (fancy assignment of (N, 3) float32 rows is several times slower).
    """
    if a.ndim < 1 or a.size == 0 or not a.flags.c_contiguous or a.dtype.hasobject:
        return None
    rows = a.reshape(a.shape[0], -1)
    return rows.view(np.dtype((np.void, rows.shape[1] * a.itemsize))).reshape(a.shape[0])


def _put_rows(out: np.ndarray, rows: np.ndarray, values: np.ndarray) -> None:
    """``out[rows] = values``: rows of ``values`` (shape (len(rows), ...)) into the rows ``rows``
    (ndarray of int) of ``out``, in place.

    Where both arrays are C-contiguous with rows of one dtype and layout, whole rows are moved
    (:func:`_row_records`); otherwise NumPy's fancy assignment (with its casting and
    broadcasting) does it. The result is the same.
    """
    values = np.asarray(values)
    if values.dtype == out.dtype and values.shape == (len(rows),) + out.shape[1:]:
        out_records, value_records = _row_records(out), _row_records(values)
        if out_records is not None and value_records is not None:
            np.put(out_records, rows, value_records)
            return
    out[rows] = values


# Elements per block of sqnorm: a float64 temporary that stays in cache (a full-size one would
# cost a fresh allocation, and its page faults, on every call).
_SQNORM_BLOCK = 1 << 15


def _sqnorm_blocks(parts) -> float:
    """The sum over the 1-D arrays ``parts`` of their sums over blocks of :data:`_SQNORM_BLOCK`
    elements of ``sum(square(block, dtype=float64))``, in one reused float64 buffer."""
    buffer = np.empty(_SQNORM_BLOCK, dtype=np.float64)
    total = 0.0
    for part in parts:
        subtotal = 0.0
        for begin in range(0, part.size, _SQNORM_BLOCK):
            source = part[begin:begin + _SQNORM_BLOCK]
            block = buffer[: source.size]
            block[...] = source  # cast, then square in place: the values of a float64 square
            np.square(block, out=block)
            subtotal += float(block.sum())
        total += subtotal
    return total


def sqnorm(a: np.ndarray, rows: np.ndarray | None = None) -> float:
    """``||a||_F^2`` (of the rows ``rows`` of ``a`` when given), accumulated in float64.

    Blockwise, so that no full-size float64 temporary is made; pairwise summation within a
    block, so the value is that of ``np.sum(np.square(a, dtype=float64))`` to about 1e-16
    relative.

    Parameters
    ----------
    a : ndarray
    rows : ndarray of int, optional
        Row indices of ``a`` (negative ones count from the end, as in ``a[rows]``).
    """
    a = np.asarray(a)
    if rows is None:
        flat = a.reshape(-1)
        if flat.size <= _SQNORM_BLOCK:
            return float(np.sum(np.square(flat, dtype=np.float64)))
        return _sqnorm_blocks([flat])
    return _sqnorm_of_rows(a, np.asarray(rows).reshape(-1), checked=False)


def _sqnorm_of_rows(a: np.ndarray, rows: np.ndarray, *, checked: bool) -> float:
    """:func:`sqnorm` of the rows ``rows`` (1-D) of ``a``; ``checked``: the caller knows each is
    in ``range(len(a))`` (a compaction's dropped columns), so NumPy need not check them."""
    width = max(1, int(np.prod(a.shape[1:], dtype=np.int64)))
    step = max(1, _SQNORM_BLOCK // width)
    gathered = np.empty((min(step, rows.size),) + a.shape[1:], dtype=a.dtype)
    # mode 'clip', a no-op on rows in range, spares the check of the default mode and the copy
    # of the output it makes (about a tenth of the time on a panel)
    mode = "clip" if checked else "raise"

    def blocks():
        # chunks of whole rows gathered into one reused buffer
        for begin in range(0, rows.size, step):
            part = gathered[: min(step, rows.size - begin)]
            np.take(a, rows[begin:begin + step], axis=0, out=part, mode=mode)
            yield part.reshape(-1)

    return _sqnorm_blocks(blocks())


@dataclass(frozen=True, eq=False)
class Subproblem:
    """Eq. S.4 restricted to the coupled columns of ``P``, and the map back to the full panel.

    Attributes
    ----------
    problem : Problem
        The restricted problem (the full one when nothing is dropped).
    columns : ndarray of int or None
        Kept columns of the full problem; None: all.
    template : ndarray, shape (N, C)
        The projected start in the solver's dtype; its dropped rows are the values the result
        keeps there.
    rest_sqnorm : float
        ``||template[dropped]||_F^2``, so that relative changes are those of the full iterate;
        computed when first asked for (a run that records no change never pays for it).
    source : Problem
        The full problem it was made from.
    """

    problem: Any
    columns: np.ndarray | None
    template: np.ndarray
    source: Any

    @cached_property
    def rest_sqnorm(self) -> float:
        if self.columns is None:
            return 0.0
        # the whole minus the kept rows: two passes over contiguous memory instead of a gather
        # of the (many) dropped rows; exact to about 1e-16 of ||template||^2
        kept = _sqnorm_of_rows(self.template, self.columns, checked=True)
        return max(sqnorm(self.template) - kept, 0.0)

    @classmethod
    def of(cls, problem, x_full: np.ndarray, *, compact: bool = True) -> "Subproblem":
        """The subproblem of ``problem`` around the projected start ``x_full`` (N, C).

        ``compact=False`` keeps every column (the subproblem is ``problem`` itself).
        """
        if not compact:
            return cls(problem, None, x_full, problem)
        columns, reduced, dropped = _coupled(problem.operator)
        if columns is None:
            return cls(problem, None, x_full, problem)
        n_columns = columns.size + dropped.size
        if np.shape(x_full)[:1] != (n_columns,):  # then the dropped columns are its rows
            raise OperatorError(f"expected a start with {n_columns} rows, got shape "
                                f"{np.shape(x_full)}")
        cached = _RESTRICTED_CACHE.get(problem)
        if cached is None or cached[0] is not reduced:
            cached = (reduced, _restricted_problem(problem, columns, reduced))
            _RESTRICTED_CACHE[problem] = cached
        return cls(cached[1], columns, x_full, problem)

    def belongs_to(self, problem) -> bool:
        """Whether this subproblem was made from ``problem`` (the same object)."""
        return self.source is problem

    def restrict(self, x_full: np.ndarray) -> np.ndarray:
        """Rows of a full array (N, ...) that the subproblem keeps (a copy when reduced)."""
        # np.take: several times faster than x_full[columns] on (N, 3) rows, the same values
        return x_full if self.columns is None else np.take(x_full, self.columns, axis=0)

    def expand(self, x: np.ndarray) -> np.ndarray:
        """A full iterate (N, C), a new array, from a subproblem iterate."""
        out = self.template.copy()
        if self.columns is None:
            out[...] = x
        else:
            _put_rows(out, self.columns, x)
        return out

    def relative_change(self, x_new: np.ndarray, x_old: np.ndarray) -> float:
        """``||x_new - x_old||_F / max(||x_old||_F, tiny)`` of the full iterates.

        ``tiny`` is the smallest normal number of ``x_old``'s dtype.
        """
        tiny = float(np.finfo(x_old.dtype).tiny) if x_old.dtype in _FLOATS else 1e-308
        return self.change_of_sums(sqnorm(x_new - x_old), sqnorm(x_old), tiny)

    def change_of_sums(self, diff_sq: float, old_sq: float, tiny: float) -> float:
        """:meth:`relative_change` from the kept columns' ``||x_new - x_old||^2`` and
        ``||x_old||^2`` (the dropped ones count in the denominator)."""
        return math.sqrt(diff_sq) / max(math.sqrt(old_sq + self.rest_sqnorm), tiny)


def compact_problem(problem, *, backend: str | None = None):
    """``problem`` restricted to the columns that some row of ``P`` reaches.

    Parameters
    ----------
    problem : Problem
        Its operator must be compactable (a :class:`~solvers.SparseOperator`, whatever its
        backend).
    backend : str, optional
        Product backend of the compact operator (see :func:`solvers.backends.select_backend`);
        default: the operator's own.

    Returns
    -------
    compact : Problem
        Same target; fixed mask, values and array bounds restricted to the kept columns.
    compaction : ColumnCompaction
        ``compaction.expand(result.x, fill=x0)`` maps a solution back (dropped pixels keep
        ``x0``; they do not change the retinal image).

    Raises
    ------
    OperatorError
        If the operator has no ``compacted()``.

    Notes
    -----
    Every solver of this package gives the same iterates on the kept columns as on the full
    problem: a dropped column has zero gradient and zero SART weight ``v``, so it only ever holds
    its projected start. :meth:`IterativeSolver.run` does this by itself; this function is for
    callers that step a solver by hand.
    """
    op = problem.operator
    compacted = getattr(op, "compacted", None)
    if not callable(compacted):
        raise OperatorError(
            f"compact_problem needs an operator with compacted() (a SparseOperator), got {op!r}"
        )
    compact_op, compaction = compacted()
    if backend not in (None, "auto"):
        compact_op = compact_op.with_backend(backend)  # the same operator when it is that one
    if compaction.is_identity and compact_op is op:
        return problem, compaction
    return _restricted_problem(problem, compaction.columns, compact_op), compaction
