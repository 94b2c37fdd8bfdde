"""SART kernel, P builder and eye-box scaling benchmark: ``python benchmarks/speed.py [--quick]``."""

import sys

from defectfix.cli import main

if __name__ == "__main__":
    sys.argv = ["defectfix", "bench", "speed", *sys.argv[1:]]
    main()
