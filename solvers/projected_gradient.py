"""Accelerated projected gradient (FISTA with adaptive restart) for eq. S.4, on the own kernel.

Minimises ``0.5 ||P m - r||^2`` over ``D m = d, lower <= m <= upper`` with steps ``1 / L``, ``L``
a power-iteration estimate of ``||P||_2^2``. Fixed entries are kept fixed by the projection
(clamp, then fix), so every iterate is feasible.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, ClassVar

import numpy as np

from .base import (
    IterateState,
    IterativeSolver,
    check_choice,
    check_number,
    check_positive_int,
    lipschitz_constant,
    native_of,
    residual_and_objective,
    typed_operator,
)
from .compaction import Subproblem
from .constraints import Constraints, project
from .problem import Problem

__all__ = ["ProjectedGradient", "PGState"]


@dataclass(kw_only=True)
class PGState(IterateState):
    """State of a :class:`ProjectedGradient` run (the fields of :class:`~solvers.base.IterateState`
    plus the momentum).

    Attributes
    ----------
    x_prev : ndarray, shape (n, C)
        The previous iterate (equal to ``x`` in an initial state).
    residual_prev : ndarray, shape (M, C)
        ``P x_prev - r``; with ``residual`` it gives ``P y - r`` of the extrapolated point
        without another product.
    t : float
        FISTA's momentum parameter (1 after a restart).
    step : float
        ``1 / L``.
    restarts : int
        Momentum restarts so far.
    """

    x_prev: np.ndarray
    residual_prev: np.ndarray
    t: float
    step: float
    restarts: int
    operator: Any
    target: np.ndarray
    constraints: Constraints

    def extras(self) -> dict:
        return {"restarts": self.restarts}


@dataclass
class ProjectedGradient(IterativeSolver):
    """Accelerated projected gradient for eq. S.4 (FISTA with adaptive restart).

    Parameters
    ----------
    max_iter : int, optional
        Maximum number of iterations (default 100); 0 returns the projected start.
    tol : float, optional
        Stop when the relative change of the iterate ``||x_k - x_{k-1}||_F / ||x_{k-1}||_F``
        falls below ``tol`` (default 1e-5; 0 disables), the rule SART uses.
    kkt_tol : float, optional
        Also stop when the projected-gradient residual (:meth:`Problem.kkt_residual`) falls
        below ``kkt_tol`` (default 0: off; when on it costs one more product with ``P^T``
        per iteration).
    dtype : {numpy.float32, numpy.float64}, optional
        Dtype of the iterate and of every product with ``P`` (default float32). Norms and
        objectives are accumulated in float64.
    acceleration : bool, optional
        Nesterov / FISTA momentum (default True); False is plain projected gradient.
    restart : {'gradient', 'function', None}, optional
        Adaptive restart of the momentum (O'Donoghue & Candes 2015): 'gradient' (default)
        when ``<y_k - x_{k+1}, x_{k+1} - x_k> > 0``, 'function' when the objective rises,
        None never.
    lipschitz : float, optional
        ``L``, an upper bound of ``||P||_2^2``; default the power-iteration estimate times
        ``safety`` (cached per operator).
    power_iterations : int, optional
        Products with ``P^T P`` for the estimate (default 50).
    safety : float, optional
        Factor (>= 1) applied to the power-iteration estimate, which approaches ``L`` from
        below (default 1.02).
    record_objective, record_kkt : bool, optional
        Record the objective (default True; free: ``P x`` is needed anyway) and the
        projected-gradient residual (default False) of every iterate in the history.

    Notes
    -----
    One iteration, with ``t_0 = 1`` and ``x_{-1} = x_0``::

        t_{k+1} = (1 + sqrt(1 + 4 t_k^2)) / 2
        y_k     = x_k + ((t_k - 1) / t_{k+1}) (x_k - x_{k-1})
        x_{k+1} = fix(clip(y_k - P^T (P y_k - r) / L))

    ``P y_k`` is a combination of ``P x_k`` and ``P x_{k-1}``, so an iteration costs one
    product with ``P^T`` and one with ``P``. Only the columns of ``P`` that carry weight are
    iterated (:class:`~solvers.compaction.Subproblem`); the others keep their start values.

    Warm start: ``run(problem, x0=result.x)`` restarts the momentum at ``result.x``;
    ``run(problem, x0=result)`` with a previous result of this solver on the same problem
    continues exactly (iterate, momentum and step), so two runs of k iterations equal one of
    2k.

    References
    ----------
    A. Beck and M. Teboulle, "A fast iterative shrinkage-thresholding algorithm for linear
    inverse problems", SIAM J. Imaging Sci. 2, 2009. B. O'Donoghue and E. Candes, "Adaptive
    restart for accelerated gradient schemes", Found. Comput. Math. 15, 2015.

    Examples
    --------
    >>> import scipy.sparse as sp
    >>> from solvers import Problem
    >>> P = sp.random_array((30, 20), density=0.4, rng=0, format="csr")
    >>> problem = Problem(P, P @ np.full((20, 3), 0.5), None, None)
    >>> result = ProjectedGradient(max_iter=500, tol=1e-9, dtype=np.float64).run(problem)
    >>> bool(result.kkt_residual < 1e-6)
    True
    """

    name: ClassVar[str] = "pg"

    dtype: Any = np.float32
    acceleration: bool = True
    restart: str | None = "gradient"
    lipschitz: float | None = None
    power_iterations: int = 50
    safety: float = 1.02

    def __post_init__(self):
        super().__post_init__()
        check_choice(self.restart, "restart", ("gradient", "function", None))
        self.power_iterations = check_positive_int(self.power_iterations, "power_iterations")
        if self.lipschitz is not None:
            self.lipschitz = check_number(self.lipschitz, "lipschitz", 0.0, strict=True)
        self.safety = check_number(self.safety, "safety", 1.0)

    # ------------------------------------------------------------------ solver API

    def step_size(self, operator) -> float:
        """``1 / L`` for ``operator`` (0 for a zero operator, which then never moves)."""
        if self.lipschitz is not None:
            return 1.0 / self.lipschitz
        estimate = lipschitz_constant(operator, iterations=self.power_iterations)
        return 1.0 / (self.safety * estimate) if estimate > 0 else 0.0

    def _start(self, subproblem: Subproblem) -> PGState:
        """``P x0 - r`` and the step at the projected start of ``subproblem``."""
        p = subproblem.problem
        dt = self.dtype
        op = typed_operator(p.operator, dt)
        target = p.cast("target", dt)
        x = subproblem.restrict(subproblem.template).astype(dt, copy=True)
        residual, objective = residual_and_objective(op, x, target, dt)
        return PGState(
            iteration=0, x=x, residual=residual, objective=objective,
            change=math.inf, subproblem=subproblem, x_prev=x, residual_prev=residual, t=1.0,
            step=self.step_size(p.operator), restarts=0, operator=op, target=target,
            constraints=Constraints.of(p, dt),
        )

    def update(self, x, state: PGState, problem: Problem) -> tuple[np.ndarray, PGState]:
        """One accelerated projected-gradient iteration.

        Parameters
        ----------
        x : ndarray, shape (n, C)
            The current subproblem iterate, normally ``state.x`` (not modified). Another
            array restarts the momentum there.
        state : PGState
        problem : Problem

        Returns
        -------
        x_new : ndarray, shape (n, C)
            Feasible next iterate, a new array.
        state : PGState
            Describing ``x_new``.
        """
        dt = self.dtype
        op = state.operator
        if x is not state.x:  # not the iterate the state was made for: restart there
            x = np.asarray(x, dtype=dt)
            residual, objective = residual_and_objective(op, x, state.target, dt)
            state = replace(state, x=x, residual=residual, x_prev=x, residual_prev=residual,
                            t=1.0, objective=objective)
        t = state.t
        if self.acceleration:
            t_next = 0.5 * (1.0 + math.sqrt(1.0 + 4.0 * t * t))
            beta = (t - 1.0) / t_next
        else:
            t_next, beta = 1.0, 0.0
        if beta > 0.0:
            b = dt.type(beta)
            y = x + b * (x - state.x_prev)
            residual_y = state.residual + b * (state.residual - state.residual_prev)
        else:
            y, residual_y = x, state.residual
        native = native_of(op, dt)  # the native kernels' P^T pass and fused residual pass
        gradient = (native.rmatvec(residual_y) if native is not None
                    else np.asarray(op.rmatvec(residual_y), dtype=dt))
        x_new = y - dt.type(state.step) * gradient
        project(x_new, state.constraints, out=x_new)
        residual_new, objective = residual_and_objective(op, x_new, state.target, dt)

        restarts = state.restarts
        if self.acceleration and self.restart is not None:
            if self.restart == "gradient":
                rising = float(np.vdot((y - x_new).ravel(), (x_new - x).ravel())) > 0.0
            else:
                rising = objective > state.objective
            if rising:
                t_next = 1.0
                restarts += 1
        new_state = replace(
            state, iteration=state.iteration + 1, x=x_new, residual=residual_new,
            objective=objective, change=state.subproblem.relative_change(x_new, x),
            x_prev=x, residual_prev=state.residual, t=t_next, restarts=restarts,
        )
        return x_new, new_state

    # ------------------------------------------------------------------ helpers

    def _info(self, state: PGState) -> dict:
        return {"step": state.step, "restarts": state.restarts}

