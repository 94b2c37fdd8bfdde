"""Solver accuracy benchmark: ``python benchmarks/accuracy.py [--quick] [--out DIR] ...``.

The same as ``defectfix bench accuracy``; see :mod:`defectfix.bench.accuracy`.
"""

import sys

from defectfix.cli import main

if __name__ == "__main__":
    sys.argv = ["defectfix", "bench", "accuracy", *sys.argv[1:]]
    main()
