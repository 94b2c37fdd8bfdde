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

import importlib.util

from .errors import OperatorError, OptionError, ProblemError, SolverError
from .lbfgsb import LBFGSB
from .backends import available_backends, select_backend, set_backend
from .compaction import ColumnCompaction, compact_problem
from .operators import (
    LinearOperator,
    SparseOperator,
    TorchCSROperator,
    aslinearoperator,
    dottest,
    fast_operator,
)
from .plugins import SolverPluginWarning
from .problem import Problem
from .projected_gradient import ProjectedGradient
from .constraints import Constraints, fix_values, project, projection_box
from .reference import Reference
from .registry import available, get, load_plugins, register, solve, unregister
from .result import SolverResult
from .sart import SART, SARTKernel, SARTState, sart_weights

__all__ = [
    "Problem",
    "solve",
    "available",
    "register",
    "unregister",
    "get",
    "SART",
    "SARTState",
    "SARTKernel",
    "sart_weights",
    "ProjectedGradient",
    "LBFGSB",
    "Reference",
    "load_plugins",
    "SolverPluginWarning",
    "JAXOPT_AVAILABLE",
    "SolverResult",
    "LinearOperator",
    "SparseOperator",
    "TorchCSROperator",
    "fast_operator",
    "available_backends",
    "select_backend",
    "set_backend",
    "aslinearoperator",
    "dottest",
    "ColumnCompaction",
    "compact_problem",
    "Constraints",
    "projection_box",
    "fix_values",
    "project",
    "SolverError",
    "ProblemError",
    "OperatorError",
    "OptionError",
]

for _solver in (SART, ProjectedGradient, LBFGSB, Reference):
    register(_solver.name, _solver)


def _installed(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):  # e.g. a module blocked with sys.modules[name] = None
        return False


#: Whether jax and jaxopt are installed, so that 'jaxopt-pg' and 'jaxopt-lbfgsb' are registered.
JAXOPT_AVAILABLE = _installed("jax") and _installed("jaxopt")


def _jaxopt_factory(class_name: str):
    """A factory that imports :mod:`solvers.jaxopt_backend` (and jax) only when first used."""

    def factory(**options):
        try:
            from . import jaxopt_backend
        except Exception as exc:  # installed but broken: say so instead of a traceback
            raise SolverError(
                f"the jaxopt backend cannot be imported ({type(exc).__name__}: {exc}); "
                "install it with: pip install 'defectfix[jax]'"
            ) from exc
        return getattr(jaxopt_backend, class_name)(**options)

    factory.__name__ = factory.__qualname__ = class_name
    return factory


if JAXOPT_AVAILABLE:
    register("jaxopt-pg", _jaxopt_factory("JaxoptProjectedGradient"))
    register("jaxopt-lbfgsb", _jaxopt_factory("JaxoptLBFGSB"))
