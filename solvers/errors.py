"""Named exceptions of the :mod:`solvers` package.

Every error a caller can cause derives from :class:`SolverError`, itself a :class:`ValueError`,
so code that catches ``ValueError`` keeps working. Messages name the shapes or values received.
"""

__all__ = [
    "SolverError",
    "ProblemError",
    "OperatorError",
    "OptionError",
]


class SolverError(ValueError):
    """Base class of every error caused by bad input to :mod:`solvers`."""


class ProblemError(SolverError):
    """A problem is malformed (shapes, bounds, fixed values) or names an unknown method."""


class OperatorError(SolverError):
    """An operator cannot be built, or was applied to an array of the wrong shape."""


class OptionError(SolverError):
    """A solver hyperparameter is out of range or unknown."""
