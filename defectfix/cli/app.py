"""The ``defectfix`` application: the root Typer app, its command groups and :func:`main`.

Each command group lives in its own module of this package and adds itself through
``register(app)``; they share :mod:`.common` and import nothing from here.
"""

from __future__ import annotations

import sys

import click
import typer

from ..errors import DefectfixError
from . import batch, bench, correct, defects, deploy, serve
from . import compile as compile_group  # the module name would hide the builtin compile here
from .common import console

__all__ = ["app", "main"]

app = typer.Typer(help="Defect correction for near-eye light field displays.", no_args_is_help=True,
                  add_completion=False)

for group in (correct, defects, batch, compile_group, deploy, serve, bench):
    group.register(app)
del group


def main() -> None:
    """Console entry point: runs the app and turns bad input into one line and exit code 2."""
    import solvers

    try:
        code = app(standalone_mode=False)
    except click.exceptions.Abort:
        console.print("aborted")
        sys.exit(130)
    except click.exceptions.ClickException as exc:
        exc.show()
        sys.exit(exc.exit_code)
    except (DefectfixError, solvers.ProblemError) as exc:
        print(f"defectfix: error: {exc}", file=sys.stderr)
        sys.exit(2)
    sys.exit(code or 0)
