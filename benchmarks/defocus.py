"""Retinal defocus benchmark (seed Appendix D): ``python benchmarks/defocus.py [--quick]``."""

import sys

from defectfix.cli import main

if __name__ == "__main__":
    sys.argv = ["defectfix", "bench", "defocus", *sys.argv[1:]]
    main()
