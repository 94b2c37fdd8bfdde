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
        Where to write the result; pass ``x`` itself to project in place. Another array (of
        another dtype too) spares a copy of ``x`` made only to be clamped.

    Returns
    -------
    ndarray, shape (N, C)
        ``clip(x, lower, upper)``, computed in the result's dtype (``out``'s, else ``x``'s; ``x``
        and the bounds are cast to it first). A new array unless ``out`` is given; ``x`` is not
        modified otherwise.
    """
    lower, upper = bounds
    x = np.asarray(x)
    dtype = x.dtype if out is None else out.dtype
    return np.clip(x, lower, upper, out=out, casting="unsafe", dtype=dtype)


def fix_values(x, fixed_mask, fixed_values, *, out=None, fixed_index=None) -> np.ndarray:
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
    fixed_index : ndarray of int, optional
        ``np.flatnonzero(fixed_mask)`` where the caller keeps it (:attr:`Problem.fixed_index`,
        :attr:`Constraints.fixed_index`): the fixed entries are then written by their flat
        index, without a pass of the mask over the whole array (a panel has a few thousand
        defects in millions of entries). The result is the same.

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
    if fixed_index is None:
        np.copyto(out, fixed_values, where=np.asarray(fixed_mask, dtype=bool), casting="unsafe")
    else:
        np.put(out, fixed_index, np.asarray(fixed_values).reshape(-1)[fixed_index])
    return out


def project(x, constraints, *, out=None) -> np.ndarray:
    """Project onto the feasible set of eq. S.4: clamp to the bounds, then fix.

    Parameters
    ----------
    x : ndarray, shape (N, C)
    constraints : Problem or Constraints
        Anything with ``lower``, ``upper``, ``fixed_mask`` and ``fixed_values`` (and optionally
        ``fixed_index``, see :func:`fix_values`).
    out : ndarray, optional
        Where to write the result; pass ``x`` itself to project in place. The projection is
        computed in ``out``'s dtype (``x`` is cast to it first).

    Returns
    -------
    ndarray, shape (N, C)
        Fixed entries equal their values exactly (fixed values win over the bounds; a valid
        :class:`~solvers.Problem` has them inside the bounds anyway), all others lie in the box.
        In ``x``'s dtype: "exact" means equal to ``fixed_values.astype(x.dtype)``.
    """
    out = projection_box(x, (constraints.lower, constraints.upper), out=out)
    return fix_values(out, constraints.fixed_mask, constraints.fixed_values, out=out,
                      fixed_index=getattr(constraints, "fixed_index", None))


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
    fixed_index : ndarray of int, or None
        ``np.flatnonzero(fixed_mask)``, where known (see :func:`fix_values`).
    """

    lower: Any
    upper: Any
    fixed_mask: np.ndarray
    fixed_values: np.ndarray
    fixed_index: np.ndarray | None = None

    @classmethod
    def of(cls, problem, dtype) -> "Constraints":
        """The constraints of ``problem`` (a :class:`~solvers.Problem`) in ``dtype``."""
        dtype = np.dtype(dtype)
        return cls(_typed_bound(problem.lower, dtype), _typed_bound(problem.upper, dtype),
                   problem.fixed_mask, problem.cast("fixed_values", dtype), problem.fixed_index)

    @property
    def bounds(self) -> tuple:
        """``(lower, upper)`` as :func:`projection_box` takes them."""
        return (self.lower, self.upper)
