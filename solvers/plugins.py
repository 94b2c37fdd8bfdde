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

This module finds and imports them (:func:`discover`) and keeps what happened to each
(:func:`plugin_status`); :func:`solvers.registry.load_plugins` registers them. It imports
nothing of the registry.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from importlib import metadata
from typing import Any, Callable

__all__ = ["ENTRY_POINT_GROUP", "Discovered", "SolverPluginWarning", "begin_scan", "discover",
           "plugin_status", "skip"]

#: Entry-point group scanned for solver plug-ins.
ENTRY_POINT_GROUP = "defectfix.solvers"

# name -> 'loaded' | a reason it was skipped; None until the first load.
_STATUS: dict[str, str] | None = None


class SolverPluginWarning(UserWarning):
    """A solver plug-in could not be loaded; the message says which and why."""


def _entry_points():
    return metadata.entry_points(group=ENTRY_POINT_GROUP)


@dataclass(frozen=True)
class Discovered:
    """One entry point of the group, imported.

    Attributes
    ----------
    name : str
        The entry point's name, as written.
    where : str
        Its value, ``module:attribute``.
    factory : callable or None
        The loaded object when it is callable, else None.
    problem : str or None
        Why it cannot be used (an import error, not callable), else None.
    """

    name: str
    where: str
    factory: Callable[..., Any] | None
    problem: str | None


def begin_scan(*, reload: bool = False) -> dict[str, str] | None:
    """Start a scan: the status dict to fill, or None when plug-ins were scanned already.

    The status is in place before any plug-in is imported, so that a plug-in calling
    :func:`solvers.available` while it is imported does not start another scan.
    """
    global _STATUS
    if _STATUS is not None and not reload:
        return None
    _STATUS = dict(_STATUS or {})
    return _STATUS


def discover(*, skip: Callable[[str], bool] = lambda name: False) -> list[Discovered]:
    """Import the objects of the installed ``defectfix.solvers`` entry points.

    Parameters
    ----------
    skip : callable, optional
        ``skip(entry_point_name)`` True leaves that entry point out without importing it (one
        already loaded).

    Returns
    -------
    list of Discovered
        In the order the installation lists them; nothing is registered here (that is
        :func:`solvers.load_plugins`'s job).

    Warns
    -----
    SolverPluginWarning
        When the installation's metadata cannot be listed at all.
    """
    try:
        entry_points = list(_entry_points())
    except Exception as exc:  # a broken installation's metadata must not break solvers
        warnings.warn(f"could not list solver plug-ins: {exc}", SolverPluginWarning,
                      stacklevel=3)
        return []
    found = []
    for ep in entry_points:
        if skip(str(ep.name)):
            continue
        where = f"{ep.value}"
        try:
            factory = ep.load()
        except Exception as exc:  # noqa: BLE001 - any failure of third-party code
            found.append(Discovered(str(ep.name), where, None,
                                    f"importing it raised {type(exc).__name__}: {exc}"))
            continue
        if not callable(factory):
            found.append(Discovered(str(ep.name), where, None, f"{factory!r} is not callable"))
            continue
        found.append(Discovered(str(ep.name), where, factory, None))
    return found


def skip(status: dict, name: str, where: str, reason: str) -> None:
    """Record in ``status`` that plug-in ``name`` was skipped and warn, naming it and why."""
    status[name] = f"skipped: {reason}"
    warnings.warn(
        f"solver plug-in {name!r} ({where}) was skipped: {reason}",
        SolverPluginWarning, stacklevel=4,
    )


def plugin_status() -> dict[str, str]:
    """What :func:`solvers.load_plugins` did for each entry point ({} before the first load)."""
    return dict(_STATUS or {})


def _reset() -> None:
    """Forget that plug-ins were loaded (tests); registered plug-ins stay registered."""
    global _STATUS
    _STATUS = None
