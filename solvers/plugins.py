"""Third-party solvers through the ``defectfix.solvers`` entry-point group.

A distribution declares, in its ``pyproject.toml``::

    [project.entry-points."defectfix.solvers"]
    my-solver = "my_package.module:MySolver"

The entry point's name is the solver's registry name and its object a factory:
``MySolver(**hyperparameters)`` returns a solver with ``run(problem, x0=None, callback=None)``
returning a :class:`~solvers.SolverResult` (see ``docs/solvers.md``). Plug-ins are loaded once,
the first time :func:`solvers.available` or :func:`solvers.get` needs them. A plug-in that fails
to import, is not callable, or takes a name already registered is skipped with a
:class:`SolverPluginWarning` naming it; it never breaks the built-in solvers.
"""

from __future__ import annotations

import logging
import warnings
from importlib import metadata

__all__ = ["ENTRY_POINT_GROUP", "SolverPluginWarning", "load_plugins", "plugin_status"]

logger = logging.getLogger(__name__)

#: Entry-point group scanned for solver plug-ins.
ENTRY_POINT_GROUP = "defectfix.solvers"

# name -> 'loaded' | a reason it was skipped; None until the first load.
_STATUS: dict[str, str] | None = None


class SolverPluginWarning(UserWarning):
    """A solver plug-in could not be loaded; the message says which and why."""


def _entry_points():
    return metadata.entry_points(group=ENTRY_POINT_GROUP)


def _skip(status: dict, name: str, where: str, reason: str) -> None:
    status[name] = f"skipped: {reason}"
    warnings.warn(
        f"solver plug-in {name!r} ({where}) was skipped: {reason}",
        SolverPluginWarning, stacklevel=4,
    )


def load_plugins(*, reload: bool = False) -> dict[str, str]:
    """Register the solvers of every installed ``defectfix.solvers`` entry point.

    Parameters
    ----------
    reload : bool, optional
        Scan again even if the plug-ins were loaded before (for example after installing one
        in a running process). Plug-ins registered by an earlier scan stay registered.

    Returns
    -------
    dict of str to str
        For each entry point seen, 'loaded' or ``'skipped: <reason>'``.

    Warns
    -----
    SolverPluginWarning
        For each plug-in that fails to import, is not callable, or whose name is taken.
    """
    global _STATUS
    if _STATUS is not None and not reload:
        return dict(_STATUS)
    from .registry import _REGISTRY, _key  # here: registry imports this module lazily

    status: dict[str, str] = dict(_STATUS or {})
    _STATUS = status  # set first, so a plug-in calling available() does not recurse
    try:
        entry_points = list(_entry_points())
    except Exception as exc:  # a broken installation's metadata must not break solvers
        warnings.warn(f"could not list solver plug-ins: {exc}", SolverPluginWarning,
                      stacklevel=3)
        return dict(status)
    for ep in entry_points:
        where = f"{ep.value}"
        try:
            name = _key(ep.name)
        except Exception:
            _skip(status, str(ep.name), where, "the entry point's name is not a valid name")
            continue
        if status.get(name) == "loaded":
            continue
        try:
            factory = ep.load()
        except Exception as exc:  # noqa: BLE001 - any failure of third-party code
            _skip(status, name, where, f"importing it raised {type(exc).__name__}: {exc}")
            continue
        if not callable(factory):
            _skip(status, name, where, f"{factory!r} is not callable")
            continue
        existing = _REGISTRY.get(name)
        if existing is not None and existing is not factory:
            _skip(status, name, where, "a solver of that name is already registered")
            continue
        _REGISTRY[name] = factory
        status[name] = "loaded"
        logger.debug("loaded solver plug-in %r from %s", name, where)
    return dict(status)


def plugin_status() -> dict[str, str]:
    """What :func:`load_plugins` did for each entry point ({} before the first load)."""
    return dict(_STATUS or {})


def _reset() -> None:
    """Forget that plug-ins were loaded (tests); registered plug-ins stay registered."""
    global _STATUS
    _STATUS = None
