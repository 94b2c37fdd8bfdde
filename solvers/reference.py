"""Reference optimum of eq. S.4, with an optimality certificate.

Small problems: ``scipy.optimize.lsq_linear`` (bounded least squares) on the free variables of
each channel. Large problems: a long accelerated projected-gradient run in float64, stopped by
the projected-gradient (KKT) residual. Either way the result reports its certificate:
``info['kkt_residual']`` and ``info['duality_gap']``, a proven bound on how far its objective is
above the true minimum (:meth:`Problem.duality_gap`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, ClassVar

import numpy as np
import scipy.sparse as sp

from .base import RunMonitor, check_choice, check_positive_int, sqnorm
from .compaction import coupled_columns
from .operators import sparse_matrix
from .problem import Problem
from .projected_gradient import ProjectedGradient
from .result import SolverResult

__all__ = ["Reference"]

_F64 = np.dtype(np.float64)


@dataclass
class Reference(ProjectedGradient):
    """The best attainable answer to eq. S.4 and a certificate of how close it is.

    Parameters
    ----------
    strategy : {'auto', 'lsq_linear', 'accelerated'}, optional
        'lsq_linear': ``scipy.optimize.lsq_linear`` per channel on the free variables of the
        coupled columns ('bvls', an exact active-set method, on a dense copy when a channel has
        at most ``exact_limit`` variables, else 'trf' on the sparse matrix). 'accelerated':
        :class:`ProjectedGradient` in float64 until ``kkt_tol``. 'auto' (default):
        'lsq_linear' when every channel has at most ``exact_limit`` variables, else
        'accelerated'.
    max_iter : int, optional
        Maximum iterations of the accelerated run (default 20000).
    tol : float, optional
        Relative-change test of the accelerated run (default 0: off; the certificate decides).
    kkt_tol : float, optional
        Stop the accelerated run when the projected-gradient residual is below this
        (default 1e-8).
    kkt_every : int, optional
        Evaluate that residual every ``kkt_every`` iterations (default 10; each evaluation
        costs a product with ``P^T``).
    exact_limit : int, optional
        Most variables per channel for 'bvls' (default 1000; its cost grows with the cube of
        the count).
    **kwargs
        Other :class:`ProjectedGradient` options (``restart``, ``safety``, ...); ``dtype``
        defaults to float64.

    Notes
    -----
    The result's ``info`` holds ``strategy`` (the one used), ``kkt_residual`` and
    ``duality_gap`` of the returned ``x``: its objective exceeds the minimum by at most
    ``duality_gap``, and ``||P x - P x*||^2 <= 2 duality_gap`` for every minimiser ``x*``, which
    bounds how far its retinal image can be from the optimum's.

    The 'lsq_linear' path is a direct solve: it counts as one iteration, with one history
    entry and one callback call.
    """

    name: ClassVar[str] = "reference"

    strategy: str = "auto"
    max_iter: int = 20000
    tol: float = 0.0
    kkt_tol: float = 1e-8
    kkt_every: int = 10
    dtype: Any = _F64
    exact_limit: int = 1000

    def __post_init__(self):
        super().__post_init__()
        check_choice(self.strategy, "strategy", ("auto", "lsq_linear", "accelerated"))
        self.kkt_every = check_positive_int(self.kkt_every, "kkt_every")
        self.exact_limit = check_positive_int(self.exact_limit, "exact_limit")

    def chosen_strategy(self, problem: Problem) -> str:
        """'lsq_linear' or 'accelerated': what ``strategy`` means for ``problem``."""
        if self.strategy != "auto":
            return self.strategy
        columns, _ = coupled_columns(problem.operator)
        free = problem.free_mask if columns is None else problem.free_mask[columns]
        most = int(free.sum(axis=0).max()) if free.size else 0
        return "lsq_linear" if most <= self.exact_limit else "accelerated"

    def run(self, problem: Problem, x0=None, callback=None) -> SolverResult:
        """Solve ``problem`` to certified accuracy.

        See :meth:`solvers.base.IterativeSolver.run`; the result's ``info`` carries the
        certificate (class Notes).
        """
        strategy = self.chosen_strategy(problem)
        if strategy == "lsq_linear":
            result = self._run_direct(problem, x0, callback)
        else:
            result = super().run(problem, x0, callback)
        result.info.update(strategy=strategy, kkt_residual=result.kkt_residual,
                           duality_gap=problem.duality_gap(result.x))
        return result

    def _run_direct(self, problem: Problem, x0, callback) -> SolverResult:
        from scipy.optimize import lsq_linear  # on use: importing it costs ~0.4 s at start

        monitor = RunMonitor(self, callback)
        state = self._initial_state(problem, x0)
        if self.max_iter == 0:
            return monitor.finish(problem, state, "max_iter", self._info(state))
        p = state.subproblem.problem
        x = state.x.astype(_F64, copy=True)
        lower = np.broadcast_to(p.lower, x.shape)
        upper = np.broadcast_to(p.upper, x.shape)
        matrix = _matrix(p.operator)
        iterations = 0
        for ch in range(x.shape[1]):
            free = p.free_mask[:, ch]
            if not free.any():
                continue
            rhs = p.target[:, ch] - matrix[:, ~free] @ x[~free, ch]
            a = matrix[:, free]
            bounds = (lower[free, ch], upper[free, ch])
            if a.shape[1] <= self.exact_limit:
                a = a.toarray() if sp.issparse(a) else a
                sol = lsq_linear(a, rhs, bounds=bounds, method="bvls", tol=1e-14)
            else:
                sol = lsq_linear(sp.csr_array(a), rhs, bounds=bounds, method="trf", tol=1e-12)
            x[free, ch] = np.clip(sol.x, *bounds)
            iterations += int(sol.nit)
        x = x.astype(self.dtype)
        residual = np.asarray(state.operator.matvec(x), dtype=self.dtype) - state.target
        new_state = replace(state, iteration=1, x=x, residual=residual,
                            objective=0.5 * sqnorm(residual),
                            change=state.subproblem.relative_change(x, state.x))
        reason = monitor.step(new_state) or "tol"
        info = dict(self._info(new_state), lsq_linear_iterations=iterations)
        return monitor.finish(problem, new_state, reason, info)


def _matrix(operator):
    """``P`` as a float64 CSR matrix (a protocol operator is applied to the identity)."""
    matrix = sparse_matrix(operator)
    if matrix is not None:
        return sp.csr_array(matrix, dtype=_F64)
    n = operator.shape[1]
    return np.asarray(operator.matvec(np.eye(n)), dtype=_F64)
