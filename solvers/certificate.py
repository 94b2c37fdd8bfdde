"""Proven lower bounds on the optimum of eq. S.4, and the certified stopping rule built on them.

For any ``y`` of the retina's shape, Lagrangian duality gives a lower bound on the optimum
``f* = min 0.5 ||P m - r||^2`` over the box with fixed entries (weak duality, no assumption on
``y``):

    f* >= D(y) = -0.5 ||y||^2 - <y, r> + sum_free min(l_i g_i, u_i g_i) + sum_fixed g_i d_i,
    g = P^T y.

``D`` is concave and ``D(t y) = -0.5 t^2 ||y||^2 + t B(y)``, so the best multiple of ``y`` gives
``B^2 / (2 ||y||^2)`` (for ``B > 0``; ``t = 0`` gives the trivial bound 0). At ``y = P x - r``
the gap ``f(x) - D(y)`` is the Frank-Wolfe gap of :meth:`~solvers.Problem.duality_gap`; it is
first order in the gradient of the many entries strictly inside the box and so far looser than
the true distance. The optimum's residual, on a panel with defects, is large only where the
defects cannot be compensated and zero elsewhere, so soft-thresholding the current residual
(keeping its large entries) gives dual points whose bounds are 10 to 100 times tighter on the
prototype; any ``y`` is valid, so trying several thresholds and keeping the best bound loses
nothing. Every bound is evaluated in float64 from the float32 or float64 problem data.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.sparse as sp

from .operators import sparse_matrix

__all__ = ["DualBound", "dual_value", "db_tolerance", "CERTIFIED", "BOUND_STALLED"]

#: The stop reason of a run that proved its stopping rule.
CERTIFIED = "certified"
#: The stop reason of a run whose proven gap stopped closing (``gap_stall``).
BOUND_STALLED = "bound_stalled"

#: Thresholds of the dual points, as fractions of the residual's largest magnitude: a
#: geometric grid, then the residual itself. An update tries the best so far and its neighbours
#: (the best threshold falls as the iterate converges).
_THRESHOLDS = tuple(10.0 ** (-j / 2) for j in range(9)) + (0.0,)
_FIRST = 1  # 0.32: above the best early on on the prototype (0.1)


def db_tolerance(decibels: float) -> float:
    """The relative gap ``(f - f*) / f`` below which ``10 log10(f / f*) <= decibels``.

    A retinal PSNR ``10 log10(peak^2 / MSE)`` within ``decibels`` of the optimum's is
    ``f(x) <= 10^(decibels / 10) f*``, which follows from ``f(x) - lower <= (1 - 10^(-decibels /
    10)) f(x)`` for any proven ``lower <= f*``.
    """
    return 1.0 - 10.0 ** (-float(decibels) / 10.0)


def _transpose_rows(matrix, rows: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``P^T y`` in float64 for ``y`` (len(rows), C) on the rows ``rows`` of the CSR ``matrix``:
    its entries gathered and summed per column (np.bincount), no sparse matrix built."""
    indptr = matrix.indptr
    starts, lengths = indptr[rows].astype(np.int64), np.diff(indptr)[rows].astype(np.int64)
    total = int(lengths.sum())
    offsets = np.repeat(starts - np.cumsum(lengths) + lengths, lengths) + np.arange(total)
    columns = matrix.indices[offsets]
    values = matrix.data[offsets].astype(np.float64)
    owner = np.repeat(np.arange(rows.size), lengths)
    n = matrix.shape[1]
    return np.stack([np.bincount(columns, weights=values * y[owner, c], minlength=n)
                     for c in range(y.shape[1])], axis=1)


def _bound_terms(problem, y: np.ndarray, rows: np.ndarray) -> tuple[float, float]:
    """``(||y||^2, B(y))`` of the module docstring in float64, for ``y`` nonzero only on
    ``rows`` (a row of P outside them adds nothing to ``g = P^T y``)."""
    y = y[rows]
    matrix = sparse_matrix(problem.operator)
    if matrix is not None and sp.issparse(matrix) and matrix.format == "csr":
        g = _transpose_rows(matrix, rows, y)
    else:  # an operator without a stored CSR matrix: one full product
        full = np.zeros(problem.target.shape)
        full[rows] = y
        g = np.asarray(problem.operator.rmatvec(full), dtype=np.float64)
    lower, upper = problem.bounds
    if np.ndim(lower) == 0 and np.ndim(upper) == 0 and lower == 0.0 and upper == 1.0:
        corner = np.minimum(g, 0.0)  # the panel's box, without the general case's passes
    else:
        with np.errstate(invalid="ignore"):
            lo, hi = g * np.asarray(lower, dtype=np.float64), g * np.asarray(upper, dtype=np.float64)
            corner = np.where(g == 0.0, 0.0, np.minimum(lo, hi))  # 0 * inf adds nothing
    fixed = problem.fixed_index
    fixed_g = np.take(g, fixed)
    np.put(corner, fixed, 0.0)
    fixed_sum = float(np.dot(fixed_g, np.take(problem.fixed_values, fixed).astype(np.float64)))
    target = np.asarray(problem.target[rows], dtype=np.float64)
    b = -float(np.sum(y * target)) + float(np.sum(corner)) + fixed_sum
    return float(np.sum(y * y)), b


def dual_value(problem, y) -> float:
    """The best bound ``max_t D(t y)`` (module docstring) on ``problem``'s optimum, float64.

    Parameters
    ----------
    problem : Problem
    y : ndarray, shape (M, C)
        Any dual point; ``P x - r`` of an iterate is the natural one.

    Returns
    -------
    float
        A proven lower bound on ``min problem.objective``; 0 where ``y`` gives nothing better,
        ``-inf`` never (``t = 0`` is allowed).
    """
    y = np.asarray(y, dtype=np.float64).reshape(problem.target.shape)
    rows = np.flatnonzero(np.any(y != 0.0, axis=1))
    if rows.size == 0:
        return 0.0
    a, b = _bound_terms(problem, y, rows)
    if not (b > 0.0 and math.isfinite(b)):
        return 0.0
    return b * b / (2.0 * a)


class DualBound:
    """The best proven lower bound on a problem's optimum found so far.

    Parameters
    ----------
    problem : Problem

    Attributes
    ----------
    lower : float
        The best bound so far (0 before the first :meth:`update`).
    evaluations : int
        Dual points evaluated.
    """

    def __init__(self, problem):
        self.problem = problem
        self.lower = 0.0
        self.evaluations = 0
        self._best = _FIRST
        self._updates = 0

    def update(self, residual, *, thorough: bool = False) -> float:
        """Try the soft-thresholded ``residual`` (``P x - r`` of any point) as dual points and
        keep the best bound; returns :attr:`lower`.

        The best threshold of the last update, and every other update also the next smaller
        one (the best falls as the iterate converges, and each costs a gather over the rows it
        keeps); ``thorough``: every threshold (a one-off bound of a finished solve).
        """
        e = np.asarray(residual, dtype=np.float64).reshape(self.problem.target.shape)
        scale = float(np.max(np.abs(e), initial=0.0))
        if not (scale > 0.0 and math.isfinite(scale)):
            return self.lower
        magnitude = np.abs(e)
        tried = {}
        if thorough:
            grid = range(len(_THRESHOLDS))
        else:
            tries = 2 if self._updates % 2 == 0 else 1
            grid = range(self._best, min(self._best + tries, len(_THRESHOLDS)))
        self._updates += 1
        for j in grid:
            fraction = _THRESHOLDS[j]
            y = np.copysign(np.maximum(magnitude - fraction * scale, 0.0), e) if fraction else e
            tried[j] = dual_value(self.problem, y)
            self.evaluations += 1
        self._best = max(tried, key=lambda j: (tried[j], j))  # ties: the smaller threshold
        self.lower = max(self.lower, tried[self._best])
        return self.lower

    def gap(self, objective: float) -> float:
        """The proven bound on ``objective - min``: ``objective - lower`` (>= 0)."""
        return max(float(objective) - self.lower, 0.0)
