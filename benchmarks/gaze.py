"""Eye-tracked correction along simulated gaze traces: ``python benchmarks/gaze.py [--quick]``."""

import sys

from defectfix.cli import main

if __name__ == "__main__":
    sys.argv = ["defectfix", "bench", "gaze", *sys.argv[1:]]
    main()
