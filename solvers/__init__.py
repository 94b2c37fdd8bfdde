"""Bounded least squares with fixed entries: eq. S.4 of Lanman & Luebke 2013 (Appendix E).

``argmin ||P m - r||^2  s.t.  D m = d,  lower <= m <= upper``, for all channels at once. The
package knows nothing of optics: ``P`` is any linear operator (scipy sparse, dense, or an object
with ``shape``, ``dtype``, ``matvec``, ``rmatvec``).

Examples
--------
>>> import numpy as np, scipy.sparse as sp
>>> import solvers
>>> P = sp.random_array((30, 20), density=0.3, rng=1, format="csr")
>>> problem = solvers.Problem(P, P @ np.full((20, 3), 0.5), np.zeros((20, 3), bool),
...                          np.zeros((20, 3)))
>>> result = solvers.solve(problem, method="sart", max_iter=20)
>>> result.x.shape
(20, 3)
"""

from .errors import OperatorError, OptionError, ProblemError, SolverError
from .operators import LinearOperator, SparseOperator, aslinearoperator, dottest
from .problem import Problem
from .projection import fix_values, project, projection_box
from .registry import available, get, register, solve, unregister
from .result import SolverResult
from .sart import SART, SARTState, sart_weights

__all__ = [
    "Problem",
    "solve",
    "available",
    "register",
    "unregister",
    "get",
    "SART",
    "SARTState",
    "sart_weights",
    "SolverResult",
    "LinearOperator",
    "SparseOperator",
    "aslinearoperator",
    "dottest",
    "projection_box",
    "fix_values",
    "project",
    "SolverError",
    "ProblemError",
    "OperatorError",
    "OptionError",
]

register(SART.name, SART)
