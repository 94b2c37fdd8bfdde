"""The ``defectfix`` command line (Typer). Bad input: one line on stderr and exit code 2.

=====================  ===============================================================
:mod:`.app`            the root app and :func:`main` (the console script)
:mod:`.common`         consoles, progress display, geometry loading (shared helpers)
:mod:`.correct`        ``demo``, ``correct``, ``geometry``
:mod:`.defects`        ``defects simulate``, ``defects classify``
:mod:`.batch`          ``batch``
:mod:`.deploy`         ``export-onnx``, ``bundle``, ``runtime``
:mod:`.serve`          ``serve``
:mod:`.bench`          ``bench NAME`` for every benchmark of :mod:`defectfix.bench`
=====================  ===============================================================
"""

from .app import app, main

__all__ = ["app", "main"]
