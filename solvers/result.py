"""What every solver's ``run`` returns."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["SolverResult", "STOP_REASONS"]

#: Values of :attr:`SolverResult.stop_reason`.
STOP_REASONS = ("max_iter", "tol", "certified", "bound_stalled", "callback", "stalled", "non_finite")


@dataclass
class SolverResult:
    """Outcome of a solver run.

    Attributes
    ----------
    x : ndarray, shape (N, C)
        Final iterate (feasible: fixed values exact, bounds respected), in the solver's dtype.
    iterations : int
        Number of iterations performed in this run.
    converged : bool
        True when the solver's tolerance test was met (``stop_reason`` 'tol' or 'certified').
    stop_reason : {'max_iter', 'tol', 'certified', 'bound_stalled', 'callback', 'stalled', 'non_finite'}
        Why the run ended: 'certified' when a proven bound on the distance to the optimum met
        ``gap_rtol`` / ``gap_atol``, 'bound_stalled' when that bound stopped closing (``gap_stall``), 'stalled' when the solver could make no further progress on its own
        (e.g. a failed line search), 'non_finite' when an update produced NaN or inf (``x`` is
        then the last finite iterate).
    history : list of dict
        One dict per iteration with at least ``iteration`` (1-based), ``objective``
        (``0.5 ||P x_k - r||_F^2`` or None when not recorded), ``change``
        (relative change of the iterate) and ``elapsed_s`` (seconds since the run started).
    kkt_residual : float
        Projected-gradient residual of ``x`` (:meth:`Problem.evaluate`), computed at the end;
        for a float32 solve the gradient product runs in float32.
    objective : float
        ``0.5 ||P x - r||_F^2`` of the final ``x``, float64.
    method : str
        Registry name of the solver.
    wall_time_s : float
        Duration of the whole run, final evaluation included.
    state : object, optional
        The solver's final state, for a further ``update`` or for inspection.
    info : dict
        Solver-specific extras (e.g. function evaluations, line-search restarts, the
        reference's optimality certificate); empty by default.

    Notes
    -----
    Unpacking gives the jaxopt pair: ``x, state = solver.run(problem)``.
    """

    x: np.ndarray
    iterations: int = 0
    converged: bool = False
    stop_reason: str = "max_iter"
    history: list[dict[str, Any]] = field(default_factory=list)
    kkt_residual: float = float("nan")
    objective: float = float("nan")
    method: str = ""
    wall_time_s: float = 0.0
    state: Any = field(default=None, repr=False)
    info: dict[str, Any] = field(default_factory=dict, repr=False)

    def __iter__(self):
        return iter((self.x, self.state))

    def __repr__(self) -> str:
        return (
            f"SolverResult(method={self.method!r}, x.shape={np.shape(self.x)}, "
            f"iterations={self.iterations}, converged={self.converged}, "
            f"stop_reason={self.stop_reason!r}, objective={self.objective:.6g}, "
            f"kkt_residual={self.kkt_residual:.3g}, wall_time_s={self.wall_time_s:.3g})"
        )
