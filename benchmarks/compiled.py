"""Compiled correction vs per-frame SART (issue 15):
``python benchmarks/compiled.py [--quick] [--densities IV,10] [--out DIR]``; the same as
``defectfix bench compiled`` (which has no --densities)."""

import argparse
import logging

from defectfix.bench import results_dir
from defectfix.bench.compiled import run_compiled_bench


def _density(text):
    """An ISO class name ('IV') or a class IV multiplier ('10')."""
    text = text.strip()
    try:
        return float(text)
    except ValueError:
        return text


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="single pupil, 10x class IV, two images")
    parser.add_argument("--densities", default=None,
                        help="comma-separated densities of the single pupil: ISO class names or class IV multipliers")
    parser.add_argument("--out", default=None, help="output directory (default benchmarks/results)")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    densities = tuple(_density(d) for d in args.densities.split(",")) if args.densities else None
    run_compiled_bench(args.out or results_dir(), quick=args.quick, densities=densities)
