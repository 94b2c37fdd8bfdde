"""The certified default against a long reference and SART 30: ``python benchmarks/certified.py [--quick]``."""

import sys

from defectfix.cli import main

if __name__ == "__main__":
    sys.argv = ["defectfix", "bench", "certified", *sys.argv[1:]]
    main()
