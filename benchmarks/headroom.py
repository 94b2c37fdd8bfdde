"""Brightness headroom against correction gain: ``python benchmarks/headroom.py [--quick]``."""

import sys

from defectfix.cli import main

if __name__ == "__main__":
    sys.argv = ["defectfix", "bench", "headroom", *sys.argv[1:]]
    main()
