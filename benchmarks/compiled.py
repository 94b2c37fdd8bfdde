"""Compiled correction vs per-frame SART (issue 15):
``python benchmarks/compiled.py [--quick] [--out DIR]``; the same as ``defectfix bench compiled``."""

import argparse
import logging

from defectfix.bench import results_dir
from defectfix.bench.compiled import run_compiled_bench

if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="single pupil, 10x class IV, two images")
    parser.add_argument("--out", default=None, help="output directory (default benchmarks/results)")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    run_compiled_bench(args.out or results_dir(), quick=args.quick)
