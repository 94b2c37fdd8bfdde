"""SART kernel, P builder and eye-box scaling benchmark: ``python benchmarks/speed.py [--quick]``.

The same command as ``defectfix bench speed`` (it registers only that one, so it runs alone).
"""

import typer

from defectfix.bench import speed

if __name__ == "__main__":
    app = typer.Typer(add_completion=False)
    speed.register(app)
    app()
