"""Runtime deployment benchmark (ONNX SART, GLSL resampler, per-frame loop, Figure S.7):
``python benchmarks/runtime.py [--quick] [--frames N] [--out DIR]``."""

import sys

from defectfix.cli import main

if __name__ == "__main__":
    sys.argv = ["defectfix", "bench", "runtime", *sys.argv[1:]]
    main()
