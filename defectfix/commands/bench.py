"""``defectfix bench NAME``: one sub-command per module of :mod:`defectfix.bench`."""

import importlib
import pkgutil

import typer

__all__ = ["register"]


def register(app: typer.Typer) -> None:
    from .. import bench

    bench_app = typer.Typer(help="Benchmarks (write CSV, Markdown and PNG under benchmarks/results/).",
                            no_args_is_help=True)
    for info in sorted(pkgutil.iter_modules(bench.__path__), key=lambda i: i.name):
        importlib.import_module(f"{bench.__name__}.{info.name}").register(bench_app)
    app.add_typer(bench_app, name="bench")
