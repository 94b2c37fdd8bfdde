"""Eq. S.4's constraints as one projection, shared by every solver.

``D m = d`` (fixed defect values) and ``lower <= m <= upper`` (bounds) are enforced by projecting:
clamp, then fix. Every solver (SART, projected gradient, the start point of a run) calls
:func:`project`; the signature follows jaxopt (``jaxopt/_src/projection.py``:
``projection_box(x, (lower, upper))``): the array, then the constraint's parameters.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["Constraints", "projection_box", "fix_values", "project"]


def projection_box(x, bounds, *, out=None) -> np.ndarray:
    """Euclidean projection onto the box ``lower <= x <= upper``.

    Parameters
    ----------
    x : ndarray, shape (N, C)
    bounds : tuple (lower, upper)
        Scalars or arrays broadcastable to ``x.shape`` (e.g. (N, C), (N, 1) or (C,)).
    out : ndarray, optional
        Where to write the result; pass ``x`` itself to project in place.

    Returns
    -------
    ndarray, shape (N, C)
        ``clip(x, lower, upper)``, in ``x``'s dtype (bounds are cast to it). A new array unless
        ``out`` is given; ``x`` is not modified otherwise.
    """
    lower, upper = bounds
    x = np.asarray(x)
    return np.clip(x, lower, upper, out=out, casting="unsafe", dtype=x.dtype)


def fix_values(x, fixed_mask, fixed_values, *, out=None) -> np.ndarray:
    """Set the fixed entries of ``x`` to their values (the equality constraint ``D m = d``).

    Parameters
    ----------
    x : ndarray, shape (N, C)
    fixed_mask : ndarray of bool, shape (N, C)
        True where the entry cannot change.
    fixed_values : ndarray, shape (N, C)
        Values of the fixed entries (others ignored); cast to ``x``'s dtype.
    out : ndarray, optional
        Where to write the result; pass ``x`` itself to fix in place.

    Returns
    -------
    ndarray, shape (N, C)
        A new array unless ``out`` is given.
    """
    x = np.asarray(x)
    if out is None:
        out = x.copy()
    elif out is not x:
        np.copyto(out, x, casting="unsafe")
    np.copyto(out, fixed_values, where=np.asarray(fixed_mask, dtype=bool), casting="unsafe")
    return out


def project(x, constraints, *, out=None) -> np.ndarray:
    """Project onto the feasible set of eq. S.4: clamp to the bounds, then fix.

    Parameters
    ----------
    x : ndarray, shape (N, C)
    constraints : Problem or Constraints
        Anything with ``lower``, ``upper``, ``fixed_mask`` and ``fixed_values``.
    out : ndarray, optional
        Where to write the result; pass ``x`` itself to project in place.

    Returns
    -------
    ndarray, shape (N, C)
        Fixed entries equal their values exactly (fixed values win over the bounds; a valid
        :class:`~solvers.Problem` has them inside the bounds anyway), all others lie in the box.
        In ``x``'s dtype: "exact" means equal to ``fixed_values.astype(x.dtype)``.
    """
    out = projection_box(x, (constraints.lower, constraints.upper), out=out)
    return fix_values(out, constraints.fixed_mask, constraints.fixed_values, out=out)


def _typed_bound(bound, dtype: np.dtype):
    return dtype.type(bound) if np.ndim(bound) == 0 else np.asarray(bound, dtype=dtype)


@dataclass(frozen=True, eq=False)
class Constraints:
    """The feasible set of a problem with its bounds and fixed values cast to one dtype.

    What a solver keeps in its state so that :func:`project` runs in the iterate's dtype
    without casting on every iteration.

    Attributes
    ----------
    lower, upper : scalar or ndarray broadcastable to (N, C)
    fixed_mask : ndarray of bool, shape (N, C)
    fixed_values : ndarray, shape (N, C)
    """

    lower: Any
    upper: Any
    fixed_mask: np.ndarray
    fixed_values: np.ndarray

    @classmethod
    def of(cls, problem, dtype) -> "Constraints":
        """The constraints of ``problem`` (a :class:`~solvers.Problem`) in ``dtype``."""
        dtype = np.dtype(dtype)
        return cls(_typed_bound(problem.lower, dtype), _typed_bound(problem.upper, dtype),
                   problem.fixed_mask, problem.cast("fixed_values", dtype))

    @property
    def bounds(self) -> tuple:
        """``(lower, upper)`` as :func:`projection_box` takes them."""
        return (self.lower, self.upper)
