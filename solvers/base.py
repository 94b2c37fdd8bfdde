"""What the iterative solvers share: option checks, the run loop, and the coupled subproblem.

Every solver added after SART (projected gradient, L-BFGS-B, the jaxopt backends, the reference)
builds on this module, so the stopping rule, the history, the callback protocol and the final
evaluation are written once:

- :func:`check_common_options` validates ``max_iter``, ``tol``, ``kkt_tol`` and ``dtype``.
- :class:`RunMonitor` records one history entry per iteration, calls the user's callback and
  decides when to stop; :meth:`IterativeSolver.run` drives it with ``init_state`` / ``update``,
  and a solver with its own loop (scipy's L-BFGS-B) calls it from that loop.
- :class:`Subproblem` drops the columns of ``P`` that are all zero (pixels no retinal sample
  sees): they have zero gradient, so every solver would leave them where they start, and on the
  prototype they are four fifths of the panel.

The design follows jaxopt (``jaxopt/_src/base.py``): a solver is a dataclass of
hyperparameters, the problem comes at call time, ``init_state`` / ``update`` / ``run``.
"""

from __future__ import annotations

import logging
import math
import time
import weakref
from dataclasses import dataclass, field
from typing import Any, Callable, ClassVar

import numpy as np
import scipy.sparse as sp

from .errors import OptionError, ProblemError
from .operators import SparseOperator
from .problem import Problem
from .result import SolverResult

__all__ = [
    "IterativeSolver",
    "IterateState",
    "RunMonitor",
    "Subproblem",
    "check_common_options",
    "check_number",
    "coupled_columns",
    "sparse_matrix",
    "lipschitz_constant",
    "read_only",
    "sqnorm",
    "start_point",
    "typed_operator",
]

logger = logging.getLogger(__name__)

_FLOATS = (np.dtype(np.float32), np.dtype(np.float64))

# operator -> (columns or None, reduced operator); entries vanish with their operator.
_COLUMN_CACHE: "weakref.WeakKeyDictionary[Any, tuple]" = weakref.WeakKeyDictionary()
# operator -> {dtype: operator with coefficients of that dtype}
_TYPED_CACHE: "weakref.WeakKeyDictionary[Any, dict]" = weakref.WeakKeyDictionary()
# operator -> {iterations: L}
_LIPSCHITZ_CACHE: "weakref.WeakKeyDictionary[Any, dict]" = weakref.WeakKeyDictionary()


# ------------------------------------------------------------------------------ option checks


def _check_int(value, name: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise OptionError(f"{name} must be an integer, got {value!r}")
    if value < minimum:
        raise OptionError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


def check_number(value, name: str, minimum: float = 0.0, *, strict: bool = False) -> float:
    """A finite float option that must be ``>= minimum`` (``> minimum`` when ``strict``).

    Raises
    ------
    OptionError
        Naming the option, the bound and the value received.
    """
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise OptionError(f"{name} must be a number, got {value!r}") from None
    ok = out > minimum if strict else out >= minimum
    if not (ok and math.isfinite(out)):
        raise OptionError(f"{name} must be finite and {'>' if strict else '>='} {minimum:g}, "
                          f"got {value!r}")
    return out


def _check_dtype(value) -> np.dtype:
    try:
        dtype = np.dtype(value)
    except TypeError:
        raise OptionError(f"dtype must be float32 or float64, got {value!r}") from None
    if dtype not in _FLOATS:
        raise OptionError(f"dtype must be float32 or float64, got {dtype}")
    return dtype


def check_common_options(solver) -> None:
    """Validate and normalise the hyperparameters every solver shares, in place.

    Checks ``max_iter`` (integer >= 0), ``tol`` and ``kkt_tol`` (finite, >= 0) and ``dtype``
    (float32 or float64) where the solver has them.

    Raises
    ------
    OptionError
        Naming the option and the value received.
    """
    solver.max_iter = _check_int(solver.max_iter, "max_iter", 0)
    solver.tol = check_number(solver.tol, "tol")
    if hasattr(solver, "kkt_tol"):
        solver.kkt_tol = check_number(solver.kkt_tol, "kkt_tol")
    if hasattr(solver, "dtype"):
        solver.dtype = _check_dtype(solver.dtype)


def check_positive_int(value, name: str) -> int:
    """An integer option that must be >= 1."""
    return _check_int(value, name, 1)


def check_choice(value, name: str, choices) -> Any:
    """An option that must be one of ``choices``."""
    if value not in choices:
        raise OptionError(f"{name} must be one of {', '.join(map(repr, choices))}, got {value!r}")
    return value


# ------------------------------------------------------------------------------ small helpers


def read_only(a: np.ndarray) -> np.ndarray:
    """A read-only view of ``a`` (the caller's array stays writeable)."""
    v = a.view()
    v.flags.writeable = False
    return v


def sqnorm(a: np.ndarray) -> float:
    """``||a||_F^2`` accumulated in float64."""
    return float(np.sum(np.square(a, dtype=np.float64)))


def typed_operator(op, dtype):
    """``op`` with coefficients of ``dtype``, for products in that dtype (cached per operator).

    ``op`` itself when its dtype matches. Otherwise an operator backed by a scipy sparse
    matrix other than :class:`~solvers.SparseOperator` (the torch kernel, fast in float32
    only) gets a :class:`~solvers.SparseOperator` copy of that matrix, which is several times
    faster in float64; other operators their own ``astype`` when they have one, else
    themselves.
    """
    dtype = np.dtype(dtype)
    if np.dtype(op.dtype) == dtype:
        return op
    per_op = _TYPED_CACHE.get(op) if _weakable(op) else None
    if per_op is not None and dtype in per_op:
        return per_op[dtype]
    matrix = sparse_matrix(op)
    if matrix is not None and not isinstance(op, SparseOperator):
        typed = SparseOperator(matrix, dtype=dtype)
    else:
        typed = op
        astype = getattr(op, "astype", None)
        if callable(astype):
            try:
                typed = astype(dtype)
            except Exception:  # an operator with an unrelated astype: use it as is
                typed = op
    if _weakable(op):
        _TYPED_CACHE.setdefault(op, {})[dtype] = typed
    return typed


def start_point(problem: Problem, x0, dtype) -> np.ndarray:
    """The projected start of a run, shape (N, C), a new array of ``dtype``.

    Parameters
    ----------
    problem : Problem
    x0 : ndarray, shape (N, C) (or (N,) when C = 1), optional
        None: zeros. Copied, cast, clamped to the bounds and fixed.

    Raises
    ------
    ProblemError
        If ``x0`` has the wrong shape or is not finite.
    """
    n, c = problem.x_shape
    if x0 is None:
        x = np.zeros((n, c), dtype=dtype)
    else:
        x0 = np.asarray(x0)
        if x0.ndim == 1 and c == 1:
            x0 = x0[:, None]
        if x0.shape != (n, c):
            raise ProblemError(f"x0 must have shape {(n, c)}, got {np.shape(x0)}")
        if not np.issubdtype(x0.dtype, np.number) or not np.all(np.isfinite(x0)):
            raise ProblemError("x0 contains NaN or infinite values")
        x = np.array(x0, dtype=dtype)
    np.clip(x, problem.lower, problem.upper, out=x, casting="unsafe")
    np.copyto(x, problem.fixed_values, where=problem.fixed_mask, casting="unsafe")
    return x


# ------------------------------------------------------------------------------ subproblem


def sparse_matrix(operator):
    """The scipy sparse matrix behind ``operator`` (its ``.matrix``), or None if it has none."""
    matrix = getattr(operator, "matrix", None)
    return matrix if sp.issparse(matrix) else None


def coupled_columns(operator):
    """Columns of ``P`` with an entry, and ``P`` restricted to them (cached per operator).

    Uses the column compaction of :mod:`solvers.kernels`: an operator's own ``compacted()``
    when it has one (:class:`~solvers.kernels.TorchCSROperator`), else
    :func:`~solvers.kernels.compact_columns` of its scipy sparse ``.matrix`` wrapped by
    :func:`~solvers.kernels.fast_operator`.

    Parameters
    ----------
    operator : LinearOperator

    Returns
    -------
    columns : ndarray of int or None
        Sorted column indices; None when every column is coupled or the operator exposes no
        sparse matrix (then nothing is dropped).
    reduced : LinearOperator
        ``P[:, columns]`` in the operator's dtype (``operator`` itself when ``columns`` is
        None).
    """
    try:
        return _COLUMN_CACHE[operator]
    except (KeyError, TypeError):
        pass
    from .kernels import compact_columns, fast_operator

    columns, reduced = None, operator
    compacted = getattr(operator, "compacted", None)
    if callable(compacted):
        op, compaction = compacted()
    elif sparse_matrix(operator) is not None:
        csr, compaction = compact_columns(sparse_matrix(operator))
        op = None if compaction.is_identity else fast_operator(csr, dtype=operator.dtype)
    else:
        compaction = None
    if compaction is not None and not compaction.is_identity:
        columns, reduced = compaction.columns, op
    try:
        _COLUMN_CACHE[operator] = (columns, reduced)
    except TypeError:  # not weak-referenceable: do not cache
        pass
    return columns, reduced


def _select_rows(bound, columns, n: int):
    """Rows ``columns`` of a bound that has one row per column of P (scalars pass through)."""
    if np.ndim(bound) == 2 and np.shape(bound)[0] == n and n > 1:
        return np.asarray(bound)[columns]
    return bound


@dataclass(frozen=True, eq=False)
class Subproblem:
    """Eq. S.4 restricted to the coupled columns of ``P``, and the map back to the full panel.

    A column of ``P`` that is all zero (a pixel no retinal sample sees) has zero gradient, so
    every solver leaves it where it starts: solving on the other columns and putting them back
    gives exactly the same iterates, for a fraction of the work on each vector.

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
        ``||template[dropped]||_F^2``, so that relative changes are those of the full iterate.
    source : Problem
        The full problem it was made from.
    """

    problem: Problem
    columns: np.ndarray | None
    template: np.ndarray
    rest_sqnorm: float
    source: Problem

    def belongs_to(self, problem: Problem) -> bool:
        """Whether this subproblem was made from ``problem`` (the same object)."""
        return self.source is problem

    @classmethod
    def of(cls, problem: Problem, x_full: np.ndarray) -> "Subproblem":
        """The subproblem of ``problem`` around the projected start ``x_full`` (N, C)."""
        columns, reduced = coupled_columns(problem.operator)
        if columns is None:
            return cls(problem, None, x_full, 0.0, problem)
        n = problem.shape[1]
        sub = Problem(
            reduced, problem.target, problem.fixed_mask[columns], problem.fixed_values[columns],
            _select_rows(problem.lower, columns, n), _select_rows(problem.upper, columns, n),
        )
        dropped = np.ones(n, dtype=bool)
        dropped[columns] = False
        return cls(sub, columns, x_full, sqnorm(x_full[dropped]), problem)

    def restrict(self, x_full: np.ndarray) -> np.ndarray:
        """Rows of a full iterate (N, C) that the subproblem keeps (a copy when reduced)."""
        return x_full if self.columns is None else x_full[self.columns]

    def expand(self, x: np.ndarray) -> np.ndarray:
        """A full iterate (N, C), a new array, from a subproblem iterate."""
        out = self.template.copy()
        if self.columns is None:
            out[...] = x
        else:
            out[self.columns] = x
        return out

    def relative_change(self, x_new: np.ndarray, x_old: np.ndarray) -> float:
        """``||x_new - x_old||_F / max(||x_old||_F, tiny)`` of the full iterates."""
        tiny = float(np.finfo(x_old.dtype).tiny) if x_old.dtype in _FLOATS else 1e-308
        num = math.sqrt(sqnorm(x_new - x_old))
        den = math.sqrt(sqnorm(x_old) + self.rest_sqnorm)
        return num / max(den, tiny)


# ------------------------------------------------------------------------------ Lipschitz


def lipschitz_constant(operator, *, iterations: int = 50, seed: int = 0) -> float:
    """Power-iteration estimate of ``L = ||P||_2^2``, the Lipschitz constant of the gradient.

    Parameters
    ----------
    operator : LinearOperator
    iterations : int, optional
        Products with ``P^T P`` (default 50); cached per operator and count.
    seed : int, optional
        Seed of the deterministic random start.

    Returns
    -------
    float
        The Rayleigh quotient after ``iterations`` steps, a lower bound of L that converges
        to it; solvers multiply it by a safety factor. 0.0 for a zero operator.

    Notes
    -----
    Accumulated in float64 (a float32 operator applied to float64 vectors returns float64).
    """
    per_op = _LIPSCHITZ_CACHE.get(operator) if _weakable(operator) else None
    key = (iterations, seed)
    if per_op is not None and key in per_op:
        return per_op[key]
    n = operator.shape[1]
    v = np.random.default_rng(seed).standard_normal((n, 1))
    v /= max(np.linalg.norm(v), np.finfo(np.float64).tiny)
    estimate = 0.0
    for _ in range(iterations):
        w = np.asarray(operator.rmatvec(np.asarray(operator.matvec(v), dtype=np.float64)),
                       dtype=np.float64)
        estimate = float(np.linalg.norm(w))
        if estimate == 0.0:
            break
        v = w / estimate
    if _weakable(operator):
        _LIPSCHITZ_CACHE.setdefault(operator, {})[key] = estimate
    return estimate


def _weakable(obj) -> bool:
    try:
        weakref.ref(obj)
        return True
    except TypeError:
        return False


# ------------------------------------------------------------------------------ state and loop


@dataclass(kw_only=True)
class IterateState:
    """What every solver's state holds; solver states add their own fields.

    Attributes
    ----------
    iteration : int
        Iterations done since the state was first made (a resumed state keeps counting).
    x : ndarray, shape (n, C)
        The subproblem iterate this state describes (``n`` = coupled columns), feasible.
    residual : ndarray, shape (M, C)
        ``P x - r`` (the same for the subproblem and the full problem).
    objective : float
        ``0.5 ||P x - r||_F^2`` (float64 accumulation).
    change : float
        Relative change of the full iterate in the last update (inf in an initial state).
    halt : {None, 'stalled', 'non_finite'}
        Set by an update after which the solver cannot go on.
    subproblem : Subproblem
    """

    iteration: int
    x: np.ndarray
    residual: np.ndarray
    objective: float
    change: float
    halt: str | None = None
    subproblem: Subproblem = field(repr=False)

    def full_x(self) -> np.ndarray:
        """The full iterate (N, C), a new array."""
        return self.subproblem.expand(self.x)

    def extras(self) -> dict:
        """Solver-specific values for the history entry of this state (none by default)."""
        return {}


class RunMonitor:
    """History, callback and stopping rule of one run, shared by every solver.

    Parameters
    ----------
    solver : IterativeSolver
        Supplies ``max_iter``, ``tol``, ``kkt_tol``, ``record_objective``, ``record_kkt``.
    callback : callable or None
        See :meth:`IterativeSolver.run`.

    Notes
    -----
    After each iteration :meth:`step` appends the history entry, calls the callback and
    returns why the run must stop, or None. The order of the tests is: a non-finite update,
    ``change < tol``, ``kkt_residual < kkt_tol`` (both 'tol'; the residual is evaluated every
    ``solver.kkt_every`` iterations where the solver has that option), the callback's request
    ('callback'), a solver that cannot go on ('stalled'), ``max_iter`` iterations in this run
    ('max_iter').
    """

    def __init__(self, solver, callback: Callable[[dict], Any] | None = None):
        self.solver = solver
        self.callback = callback
        self.history: list[dict[str, Any]] = []
        self.t0 = time.perf_counter()

    @property
    def iterations(self) -> int:
        """Iterations recorded in this run."""
        return len(self.history)

    def elapsed(self) -> float:
        return time.perf_counter() - self.t0

    def step(self, state: IterateState) -> str | None:
        """Record ``state`` as the next iteration; return the stop reason or None."""
        s = self.solver
        entry: dict[str, Any] = {
            "iteration": len(self.history) + 1,
            "objective": state.objective if s.record_objective else None,
            "change": state.change,
            "elapsed_s": self.elapsed(),
        }
        entry.update(state.extras())
        count = len(self.history) + 1
        check_kkt = s.kkt_tol > 0 and count % getattr(s, "kkt_every", 1) == 0
        if s.record_kkt or check_kkt:
            entry["kkt_residual"] = state.subproblem.problem.kkt_residual(state.x)
        self.history.append(entry)
        stop_requested = False
        if self.callback is not None:
            info = dict(entry, x=read_only(state.full_x()), residual=read_only(state.residual),
                        state=state)
            stop_requested = bool(self.callback(info))
        if state.halt == "non_finite":
            return "non_finite"
        if state.change < s.tol:
            return "tol"
        if check_kkt and entry["kkt_residual"] < s.kkt_tol:
            return "tol"
        if stop_requested:
            return "callback"
        if state.halt is not None:
            return state.halt
        if len(self.history) >= s.max_iter:
            return "max_iter"
        return None

    def finish(self, problem: Problem, state: IterateState, stop_reason: str,
               info: dict | None = None) -> SolverResult:
        """The result of the run: the full iterate, evaluated in float64 on ``problem``."""
        x = state.full_x()
        objective = problem.objective(x)
        kkt = problem.kkt_residual(x)
        wall = self.elapsed()
        name = self.solver.name
        logger.info("%s: %d iterations, stop=%s, objective=%.6g, kkt=%.3g, %.3f s", name,
                    self.iterations, stop_reason, objective, kkt, wall)
        return SolverResult(
            x=x, iterations=self.iterations, converged=stop_reason == "tol",
            stop_reason=stop_reason, history=self.history, kkt_residual=kkt,
            objective=objective, method=name, wall_time_s=wall, state=state,
            info=dict(info or {}),
        )


@dataclass
class IterativeSolver:
    """Base of the solvers' dataclasses: the options they share, and :meth:`run` on top of
    ``init_state`` / ``update``.

    Parameters
    ----------
    max_iter : int, optional
        Maximum number of iterations (default 100); 0 returns the projected start.
    tol : float, optional
        Stop when the relative change of the full iterate, ``||x_k - x_{k-1}||_F /
        ||x_{k-1}||_F``, falls below ``tol`` (default 1e-5; 0 disables), SART's rule.
    kkt_tol : float, optional
        Also stop when the projected-gradient residual (:meth:`Problem.kkt_residual`) falls
        below ``kkt_tol`` (default 0: off; evaluating it costs a product with ``P^T``).
    record_objective, record_kkt : bool, optional
        Record the objective (default True) and the projected-gradient residual (default
        False) of every iterate in the history.

    Notes
    -----
    A subclass is a dataclass that adds its own options (calling ``super().__post_init__()``)
    and implements

    - ``init_state(problem, x0=None) -> state`` (an :class:`IterateState`), with
      ``state.x`` the projected start restricted to the coupled columns (use
      :meth:`_subproblem`);
    - ``update(x, state, problem) -> (x_new, state_new)``, one iteration, feasible ``x_new``.
    """

    name: ClassVar[str] = ""

    max_iter: int = 100
    tol: float = 1e-5
    kkt_tol: float = 0.0
    record_objective: bool = True
    record_kkt: bool = False

    def __post_init__(self):
        check_common_options(self)

    def _subproblem(self, problem: Problem, x0) -> Subproblem:
        """The projected start of a run (``x0`` an array, a previous result or None) and its
        :class:`Subproblem`."""
        if isinstance(x0, SolverResult):
            x0 = x0.x
        return Subproblem.of(problem, start_point(problem, x0, self.dtype))

    def _info(self, state) -> dict:
        """Extra values for :attr:`SolverResult.info` (none by default)."""
        return {}

    def run(self, problem: Problem, x0=None,
            callback: Callable[[dict], Any] | None = None) -> SolverResult:
        """Iterate until ``tol``, ``kkt_tol``, ``max_iter`` or the callback stops the run.

        Parameters
        ----------
        problem : Problem
        x0 : ndarray, shape (N, C), or SolverResult, optional
            Start, projected; pass a previous ``result.x`` to warm start. Solvers that keep
            more than the iterate (momentum, memory) also accept the previous result itself
            and then continue exactly where it stopped.
        callback : callable, optional
            Called after every iteration with a dict: ``iteration`` (1-based in this run),
            ``x`` (read-only full iterate, shape (N, C)), ``objective``, ``change``,
            ``elapsed_s``, ``residual`` (read-only ``P x - r``, shape (M, C)), ``state`` (and
            ``kkt_residual`` when recorded, plus solver-specific entries). A truthy return
            value stops the run after that iteration with ``stop_reason='callback'``.

        Returns
        -------
        SolverResult
            ``stop_reason`` is 'tol' when ``change < tol`` or ``kkt_residual < kkt_tol`` (tested
            before the callback's request), 'callback', 'stalled' (the solver cannot make
            progress), 'non_finite' (an update produced NaN or inf; the last finite iterate
            is returned) or 'max_iter'. ``objective`` and ``kkt_residual`` are evaluated on the
            final ``x`` in float64.
        """
        monitor = RunMonitor(self, callback)
        state = self.init_state(problem, x0)
        x = state.x
        reason = "max_iter"
        if self.max_iter > 0:
            while True:
                x, state = self.update(x, state, problem)
                reason = monitor.step(state)
                if reason is not None:
                    break
        return monitor.finish(problem, state, reason, self._info(state))
