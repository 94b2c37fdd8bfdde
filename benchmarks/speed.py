"""SART kernel, P builder and eye-box scaling benchmark: ``python benchmarks/speed.py [--quick]``.

The same command as ``defectfix bench speed`` (it registers only that one, so it runs alone).
"""

import typer

from defectfix.cli.bench import register

if __name__ == "__main__":
    app = typer.Typer(add_completion=False)
    register(app, only="speed", group=False)
    app()
