"""SART, the simultaneous algebraic reconstruction technique (eq. S.5, S.6).

The solver is a dataclass of hyperparameters; the problem comes at call time, and ``init_state``,
``update`` and ``run`` share the shape of every solver in this package (jaxopt,
``jaxopt/_src/base.py``).
"""

from __future__ import annotations

import logging
import math
import time
import weakref
from dataclasses import dataclass, field
from typing import Any, Callable, ClassVar

import numpy as np

from .errors import OptionError, ProblemError
from .problem import Problem
from .base import start_point
from .result import SolverResult

__all__ = ["SART", "SARTState", "sart_weights"]

logger = logging.getLogger(__name__)

_FLOATS = (np.dtype(np.float32), np.dtype(np.float64))

# operator -> {dtype: (w, v)}; entries vanish with their operator.
_WEIGHT_CACHE: "weakref.WeakKeyDictionary[Any, dict]" = weakref.WeakKeyDictionary()


def _readonly(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


def _reciprocal(sums: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """``1 / sums`` where the result is finite in ``dtype`` and ``sums > 0``, else 0."""
    sums = np.asarray(sums, dtype=np.float64)
    out = np.zeros(sums.shape, dtype=np.float64)
    ok = sums > 1.0 / float(np.finfo(dtype).max)
    np.divide(1.0, sums, out=out, where=ok)
    return out.astype(dtype)


def _typed_operator(op, dtype: np.dtype):
    astype = getattr(op, "astype", None)
    if callable(astype):
        try:
            return astype(dtype)
        except Exception:  # an operator with an unrelated astype: use it as is
            return op
    return op


def _row_col_sums(op, dtype: np.dtype) -> tuple[np.ndarray, np.ndarray]:
    """Row and column sums of ``op`` in float64."""
    typed = _typed_operator(op, dtype)
    if hasattr(typed, "row_sums") and hasattr(typed, "col_sums"):
        return (np.asarray(typed.row_sums(), dtype=np.float64).reshape(-1),
                np.asarray(typed.col_sums(), dtype=np.float64).reshape(-1))
    m, n = op.shape
    rows = np.asarray(op.matvec(np.ones((n, 1))), dtype=np.float64).reshape(-1)
    cols = np.asarray(op.rmatvec(np.ones((m, 1))), dtype=np.float64).reshape(-1)
    return rows, cols


def sart_weights(operator, *, dtype=np.float32, free_mask=None) -> tuple[np.ndarray, np.ndarray]:
    """SART weight vectors ``w`` (rows) and ``v`` (columns), eq. S.6.

    Parameters
    ----------
    operator : LinearOperator, shape (M, N)
        ``P``; assumed entrywise nonnegative, as a projection matrix is.
    dtype : {numpy.float32, numpy.float64}, optional
        Dtype of the returned weights.
    free_mask : ndarray of bool, shape (N, C), optional
        When given, ``w`` is computed from the free columns only, per channel (the ``'free'``
        weighting of :class:`SART`).

    Returns
    -------
    w : ndarray, shape (M, 1), or (M, C) with ``free_mask``
        ``w_m = 1 / sum_n P_mn``.
    v : ndarray, shape (N, 1)
        ``v_n = 1 / sum_m P_mn``.

    Notes
    -----
    Sums are accumulated in float64. A sum that is not positive (an empty row or column), or so
    small that its reciprocal would overflow ``dtype``, gives weight 0, never inf or NaN: such a
    row is ignored and such a column never changes. The full weights are cached per operator
    (weakly, so the cache dies with the operator); repeated solves on the same operator reuse
    them. The returned arrays are read-only.
    """
    dtype = np.dtype(dtype)
    if dtype not in _FLOATS:
        raise OptionError(f"dtype must be float32 or float64, got {dtype}")
    cached = None
    try:
        per_op = _WEIGHT_CACHE.setdefault(operator, {})
    except TypeError:  # operator not weak-referenceable (or unhashable): no caching
        per_op = {}
    cached = per_op.get(dtype)
    if cached is None:
        rows, cols = _row_col_sums(operator, dtype)
        cached = (_readonly(_reciprocal(rows, dtype)[:, None]),
                  _readonly(_reciprocal(cols, dtype)[:, None]))
        per_op[dtype] = cached
    w, v = cached
    if free_mask is None:
        return w, v
    free = np.asarray(free_mask, dtype=np.float64)
    if free.ndim == 1:
        free = free[:, None]
    free_rows = np.asarray(operator.matvec(free), dtype=np.float64)
    return _readonly(_reciprocal(free_rows, dtype)), v


@dataclass
class SARTState:
    """State of a SART run; describes the iterate ``x`` it was made with.

    Attributes
    ----------
    iteration : int
        Iterations done since ``init_state`` (0 there).
    x : ndarray, shape (N, C)
        The iterate this state belongs to (``update`` recomputes ``residual`` if handed another
        array).
    residual : ndarray, shape (M, C)
        ``P x - r`` in the solver's dtype, reused by the next update.
    objective : float or None
        ``0.5 ||P x - r||_F^2`` (float64 accumulation), or None if not recorded.
    change : float
        Relative change ``||x_k - x_{k-1}||_F / max(||x_{k-1}||_F, tiny)`` of the last update
        (inf in the initial state).
    row_weights : ndarray, shape (M, 1) or (M, C)
        ``w`` of eq. S.6 (see :class:`SART` ``weights``).
    step : ndarray, shape (N, 1)
        ``relaxation * v``.
    """

    iteration: int
    x: np.ndarray
    residual: np.ndarray
    objective: float | None
    change: float
    row_weights: np.ndarray
    step: np.ndarray
    operator: Any = field(repr=False)
    target: np.ndarray = field(repr=False)
    lower: Any = field(repr=False)
    upper: Any = field(repr=False)
    fixed_mask: np.ndarray = field(repr=False)
    fixed_values: np.ndarray = field(repr=False)


def _sqnorm(a: np.ndarray) -> float:
    return float(np.sum(np.square(a, dtype=np.float64)))


def _view(a: np.ndarray) -> np.ndarray:
    v = a.view()
    v.flags.writeable = False
    return v


@dataclass
class SART:
    """SART for eq. S.4: bounded least squares with fixed entries, all channels at once.

    Parameters
    ----------
    relaxation : float, optional
        ``lambda`` in (0, 2) scaling the step (default 1, the seed's eq. S.5).
    max_iter : int, optional
        Maximum number of iterations (default 50); 0 returns the projected start.
    tol : float, optional
        Stop when ``||x_k - x_{k-1}||_F / max(||x_{k-1}||_F, tiny) < tol`` (default 1e-5;
        0 disables the test). ``tiny`` is the smallest normal number of ``dtype``.
    dtype : {numpy.float32, numpy.float64}, optional
        Dtype of the iterate, weights and every product with ``P`` (default float32).
        Norms and objectives are accumulated in float64.
    weights : {'full', 'free'}, optional
        Row weights ``w``. 'full' (default): eq. S.6 from all of ``P``. 'free': ``w`` from the
        free (non-fixed) columns only, per channel. ``v`` is the same for both.
    record_objective : bool, optional
        Record ``0.5 ||P x_k - r||_F^2`` of every iterate in the history (default True).
    record_kkt : bool, optional
        Also record the projected-gradient residual of every iterate (default False; costs an
        extra product with ``P`` and ``P^T`` per iteration).

    Notes
    -----
    One iteration (eq. S.5 with relaxation ``lambda``, then eq. S.4's constraints)::

        m_k = m_{k-1} - lambda v o (P^T (w o (P m_{k-1} - r)))
        m_k = fix(clip(m_k, lower, upper))

    with ``w_m = 1 / sum_n P_mn`` and ``v_n = 1 / sum_m P_mn`` (eq. S.6) and ``o`` the Hadamard
    product. Fixed entries are reset to their values and the others clamped after every
    iteration ("fixing and clamping"), so every iterate is feasible; values and bounds are cast
    to ``dtype`` first, so "exact" means equal to ``fixed_values.astype(dtype)``. With
    relaxation 1, no fixed entries and bounds (0, 1) this is exactly the seed's SART.

    ``weights='free'``: since the fixed entries never change, ``P m - r = P_F m_F - (r - P_D d)``,
    and 'free' is plain SART on that reduced system, with ``w_m = 1 / sum_{n free} P_mn``
    (per channel; 0 where a row has no free mass). Rows whose free mass is small (a retinal
    sample fed mostly by defective pixels) take larger steps than under 'full', which
    underweights them by the fraction of their mass that is fixed. ``v`` is unchanged: a free
    column's sum is the same in both systems.

    Cost per iteration: one product with ``P^T`` and one with ``P``. The product ``P m_k`` is
    computed at the end of the update and reused by the next one, so the objective recorded at
    iteration k is exactly that of ``m_k`` (the iterate after the update) for one extra
    reduction. Weights 'full' are cached per operator (see :func:`sart_weights`).

    Default start ``x0``: zeros, projected, i.e. the fixed values at fixed entries and 0
    (clamped into the bounds) elsewhere. A warm start is passing a previous ``result.x``.

    References
    ----------
    A. H. Andersen and A. C. Kak, "Simultaneous algebraic reconstruction technique (SART)",
    Ultrasonic Imaging 6, 1984. Lanman & Luebke 2013, supplement, Appendix E, eq. S.4-S.6.

    Examples
    --------
    >>> import scipy.sparse as sp
    >>> from solvers import Problem
    >>> P = sp.random_array((20, 10), density=0.5, rng=0, format="csr")
    >>> problem = Problem(P, P @ np.full((10, 3), 0.5), None, None)
    >>> result = SART(max_iter=200, tol=1e-7).run(problem)
    >>> bool(np.all((result.x >= 0) & (result.x <= 1)))
    True
    """

    name: ClassVar[str] = "sart"

    relaxation: float = 1.0
    max_iter: int = 50
    tol: float = 1e-5
    dtype: Any = np.float32
    weights: str = "full"
    record_objective: bool = True
    record_kkt: bool = False

    def __post_init__(self):
        try:
            relaxation = float(self.relaxation)
        except (TypeError, ValueError):
            raise OptionError(f"relaxation must be a number, got {self.relaxation!r}") from None
        if not 0.0 < relaxation < 2.0:
            raise OptionError(f"relaxation must lie in (0, 2), got {self.relaxation!r}")
        self.relaxation = relaxation
        if isinstance(self.max_iter, bool) or not isinstance(self.max_iter, (int, np.integer)):
            raise OptionError(f"max_iter must be an integer, got {self.max_iter!r}")
        if self.max_iter < 0:
            raise OptionError(f"max_iter must be >= 0, got {self.max_iter}")
        self.max_iter = int(self.max_iter)
        try:
            tol = float(self.tol)
        except (TypeError, ValueError):
            raise OptionError(f"tol must be a number, got {self.tol!r}") from None
        if not (tol >= 0.0 and math.isfinite(tol)):
            raise OptionError(f"tol must be finite and >= 0, got {self.tol!r}")
        self.tol = tol
        try:
            dtype = np.dtype(self.dtype)
        except TypeError:
            raise OptionError(f"dtype must be float32 or float64, got {self.dtype!r}") from None
        if dtype not in _FLOATS:
            raise OptionError(f"dtype must be float32 or float64, got {dtype}")
        self.dtype = dtype
        if self.weights not in ("full", "free"):
            raise OptionError(f"weights must be 'full' or 'free', got {self.weights!r}")

    # ------------------------------------------------------------------ solver API

    def init_state(self, problem: Problem, x0=None) -> SARTState:
        """Project the start and prepare weights, typed data and ``P x0 - r``.

        Parameters
        ----------
        problem : Problem
        x0 : ndarray, shape (N, C) (or (N,) when C = 1), optional
            Start; copied, cast to ``dtype`` and projected. Default: zeros, projected (fixed
            values at fixed entries, 0 clamped to the bounds elsewhere).

        Returns
        -------
        SARTState
            With ``state.x`` the projected start.

        Raises
        ------
        ProblemError
            If ``x0`` has the wrong shape or is not finite.
        """
        dt = self.dtype
        x = start_point(problem, x0, dt)
        lower = problem.lower if np.ndim(problem.lower) == 0 else problem.lower.astype(dt)
        upper = problem.upper if np.ndim(problem.upper) == 0 else problem.upper.astype(dt)
        if np.ndim(lower) == 0:
            lower = dt.type(lower)
        if np.ndim(upper) == 0:
            upper = dt.type(upper)
        fixed_mask = problem.fixed_mask
        fixed_values = problem.fixed_values.astype(dt)

        base_op = problem.operator
        op = _typed_operator(base_op, dt)
        w, v = sart_weights(
            base_op, dtype=dt,
            free_mask=problem.free_mask if (self.weights == "free") else None,
        )
        step = _readonly((dt.type(self.relaxation) * v).astype(dt))
        target = problem.target.astype(dt)
        residual = self._matvec(op, x) - target
        objective = 0.5 * _sqnorm(residual) if self.record_objective else None
        return SARTState(
            iteration=0, x=x, residual=residual, objective=objective, change=math.inf,
            row_weights=w, step=step, operator=op, target=target, lower=lower, upper=upper,
            fixed_mask=fixed_mask, fixed_values=fixed_values,
        )

    def update(self, x, state: SARTState, problem: Problem) -> tuple[np.ndarray, SARTState]:
        """One SART iteration (eq. S.5), then fixing and clamping.

        Parameters
        ----------
        x : ndarray, shape (N, C)
            Current iterate (not modified).
        state : SARTState
            From :meth:`init_state` or the previous :meth:`update`.
        problem : Problem

        Returns
        -------
        x_new : ndarray, shape (N, C)
            Feasible next iterate, a new array.
        state : SARTState
            Describing ``x_new``.
        """
        dt = self.dtype
        op = state.operator
        if x is not state.x:  # not the iterate the state was made for: recompute P x - r
            x = np.asarray(x, dtype=dt)
            residual = self._matvec(op, x) - state.target
        else:
            residual = state.residual
        correction = self._rmatvec(op, state.row_weights * residual)
        correction *= state.step
        x_new = x - correction
        np.clip(x_new, state.lower, state.upper, out=x_new)
        np.copyto(x_new, state.fixed_values, where=state.fixed_mask)

        residual_new = self._matvec(op, x_new) - state.target
        diff = x_new - x
        change = math.sqrt(_sqnorm(diff)) / max(math.sqrt(_sqnorm(x)), float(np.finfo(dt).tiny))
        objective = 0.5 * _sqnorm(residual_new) if self.record_objective else None
        new_state = SARTState(
            iteration=state.iteration + 1, x=x_new, residual=residual_new, objective=objective,
            change=change, row_weights=state.row_weights, step=state.step, operator=op,
            target=state.target, lower=state.lower, upper=state.upper,
            fixed_mask=state.fixed_mask, fixed_values=state.fixed_values,
        )
        return x_new, new_state

    def run(self, problem: Problem, x0=None,
            callback: Callable[[dict], Any] | None = None) -> SolverResult:
        """Iterate until ``tol``, ``max_iter`` or the callback stops the run.

        Parameters
        ----------
        problem : Problem
        x0 : ndarray, shape (N, C), optional
            Start (see :meth:`init_state`); pass a previous ``result.x`` to warm start.
        callback : callable, optional
            Called after every iteration with a dict: ``iteration`` (1-based), ``x`` (read-only
            view of the new iterate), ``objective``, ``change``, ``elapsed_s``, ``residual``
            (read-only ``P x - r``, shape (M, C)), ``state`` (and ``kkt_residual`` when recorded).
            If it returns True (truthy) the run stops after that iteration with
            ``stop_reason='callback'``.

        Returns
        -------
        SolverResult
            ``stop_reason`` is 'tol' if the tolerance test was met (checked before the callback's
            request), else 'callback' or 'max_iter'. ``objective`` and ``kkt_residual`` are
            evaluated on the final ``x`` in float64.
        """
        t0 = time.perf_counter()
        state = self.init_state(problem, x0)
        x = state.x
        history: list[dict[str, Any]] = []
        stop_reason = "max_iter"
        for _ in range(self.max_iter):
            x, state = self.update(x, state, problem)
            entry: dict[str, Any] = {
                "iteration": state.iteration,
                "objective": state.objective,
                "change": state.change,
                "elapsed_s": time.perf_counter() - t0,
            }
            if self.record_kkt:
                entry["kkt_residual"] = problem.kkt_residual(x)
            history.append(entry)
            logger.debug("sart iteration %d: objective=%s change=%.3g", state.iteration,
                         state.objective, state.change)
            stop_requested = False
            if callback is not None:
                info = dict(entry, x=_view(x), residual=_view(state.residual), state=state)
                stop_requested = bool(callback(info))
            if state.change < self.tol:
                stop_reason = "tol"
                break
            if stop_requested:
                stop_reason = "callback"
                break
        objective = problem.objective(x)
        kkt = problem.kkt_residual(x)
        wall = time.perf_counter() - t0
        logger.info("sart: %d iterations, stop=%s, objective=%.6g, kkt=%.3g, %.3f s",
                    state.iteration, stop_reason, objective, kkt, wall)
        return SolverResult(
            x=x, iterations=state.iteration, converged=stop_reason == "tol",
            stop_reason=stop_reason, history=history, kkt_residual=kkt, objective=objective,
            method=self.name, wall_time_s=wall, state=state,
        )

    # ------------------------------------------------------------------ helpers

    def _matvec(self, op, x: np.ndarray) -> np.ndarray:
        return np.asarray(op.matvec(x), dtype=self.dtype)

    def _rmatvec(self, op, y: np.ndarray) -> np.ndarray:
        out = np.asarray(op.rmatvec(y), dtype=self.dtype)
        if not out.flags.writeable:
            out = out.copy()
        return out
