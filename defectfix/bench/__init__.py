"""Benchmarks behind ``defectfix bench NAME`` (the scripts in ``benchmarks/`` call these).

Every module here measures one thing and writes its CSV + Markdown (+ PNG) under
``benchmarks/results/`` by default (:func:`results_dir`); the ``defectfix bench NAME`` commands
that run them live in :mod:`defectfix.cli.bench`.
"""

from pathlib import Path

__all__ = ["results_dir"]


def results_dir() -> Path:
    """``benchmarks/results`` of the source checkout when run from one, else ``./benchmark-results``."""
    checkout = Path(__file__).resolve().parents[2] / "benchmarks"
    return checkout / "results" if checkout.is_dir() else Path.cwd() / "benchmark-results"
