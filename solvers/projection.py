"""Constraints as projections, shared by every solver.

Eq. S.4's constraints ``D m = d`` (fixed defect values) and ``0 <= m <= 1`` (bounds) are enforced
by projecting after each iteration: clamping, then fixing. The signature of
:func:`projection_box` follows jaxopt (``jaxopt/_src/projection.py``).
"""

from __future__ import annotations

import numpy as np

__all__ = ["projection_box", "fix_values", "project"]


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


def project(x, problem, *, out=None) -> np.ndarray:
    """Project onto the feasible set of ``problem``: clamp to the bounds, then fix.

    Parameters
    ----------
    x : ndarray, shape (N, C)
    problem : Problem
        Supplies ``lower``, ``upper``, ``fixed_mask`` and ``fixed_values``.
    out : ndarray, optional
        Where to write the result; pass ``x`` itself to project in place.

    Returns
    -------
    ndarray, shape (N, C)
        Fixed entries equal their values exactly (fixed values win over the bounds; a valid
        :class:`~solvers.Problem` has them inside the bounds anyway), all others lie in the box.
    """
    out = projection_box(x, (problem.lower, problem.upper), out=out)
    return fix_values(out, problem.fixed_mask, problem.fixed_values, out=out)
