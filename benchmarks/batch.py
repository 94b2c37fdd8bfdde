"""Batch throughput benchmark: ``python benchmarks/batch.py [--panels N] [--small]``."""

import sys

from defectfix.cli import main

if __name__ == "__main__":
    sys.argv = ["defectfix", "bench", "batch", *sys.argv[1:]]
    main()
