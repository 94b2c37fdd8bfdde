"""The ``defectfix`` application: the root Typer app, its command groups and :func:`main`.

Each command group lives in its own module of this package and adds itself through
``register(app)``; they share :mod:`.common` and import nothing from here.
"""

from __future__ import annotations

import sys

import typer

from ..errors import DefectfixError
from . import batch, bench, correct, defects, deploy, serve
from . import compile as compile_group  # the module name would hide the builtin compile here
from .common import console, fail

__all__ = ["app", "main"]

app = typer.Typer(help="Defect correction for near-eye light field displays.", no_args_is_help=True,
                  add_completion=False)

for group in (correct, defects, batch, compile_group, deploy, serve, bench):
    group.register(app)
del group


def _is_usage_error(exc: BaseException) -> bool:
    """Whether ``exc`` is a click-style error meant for the user (bad option, missing argument).

    Told by what it does, not by its class: older typer raises ``click``'s exceptions, newer
    typer its own bundled copy of them, and neither derives from the other.
    """
    return (isinstance(getattr(exc, "exit_code", None), int) and callable(getattr(exc, "show", None))
            and callable(getattr(exc, "format_message", None)))


def _is_help_for_no_arguments(exc: BaseException) -> bool:
    """Whether ``exc`` only carries the help of a command run without arguments.

    Click 8.2+ and newer typer raise it (``no_args_is_help``) where older versions printed the
    help and exited 0; rich help is already printed when it is raised. Known by its name in
    either copy of click, as typer itself tells it.
    """
    return type(exc).__name__ == "NoArgsIsHelpError"


def _usage_message(exc) -> str:
    """The error's message on one line, naming the command whose ``--help`` explains it."""
    message = " ".join(str(exc.format_message()).split())
    command = getattr(getattr(exc, "ctx", None), "command_path", None)
    return f"{message} (see '{command} --help')" if command else message


def main() -> None:
    """Console entry point: runs the app and turns bad input into one line and exit code 2."""
    import solvers

    try:
        code = app(standalone_mode=False)
    except typer.Abort:  # Ctrl-D at a prompt; typer.Abort is the class the installed typer raises
        console.print("aborted")
        sys.exit(130)
    except (DefectfixError, solvers.ProblemError) as exc:
        fail(str(exc))
    except Exception as exc:
        if not _is_usage_error(exc):
            raise
        if _is_help_for_no_arguments(exc):  # as --help does, whichever click is installed
            help_text = str(exc.format_message())
            if help_text.strip():
                print(help_text)
            sys.exit(0)
        fail(_usage_message(exc))
    sys.exit(code or 0)
