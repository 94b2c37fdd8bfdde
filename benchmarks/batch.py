"""Batch throughput benchmark: ``python benchmarks/batch.py [--panels N[,N...]] [--rounds R] [--small]
[--baseline OLD_BATCH_CSV]`` (``defectfix bench batch`` without ``--baseline``; ``--panels 16,48``
runs both lot sizes into one table)."""

import argparse
import sys
from pathlib import Path

if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--panels", type=lambda text: [int(n) for n in text.split(",")], default=[8],
                        help="lot size, or several separated by commas")
    parser.add_argument("--solver", help="solver of every panel (default: the correction's default)")
    parser.add_argument("--iterations", type=int, help="iteration cap (default: the correction's)")
    parser.add_argument("--fixed", action="store_true", help="run --iterations iterations, nothing proven")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--small", action="store_true", help="a 160 x 90 panel instead of the prototype")
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results")
    parser.add_argument("--baseline", type=Path, help="an earlier batch.csv, shown as 'before'")
    parser.add_argument("--note", action="append", default=[], help="a line for batch.md (repeatable)")
    args = parser.parse_args()

    from defectfix.bench.batch import run_batch_benchmark
    from defectfix.optics import DisplayGeometry
    from defectfix.spec import CorrectionSpec

    goals = {"within_db": 0, "within_rms": 0} if args.fixed else {}
    spec = CorrectionSpec.from_options(solver=args.solver, iterations=args.iterations, **goals)

    geometry = DisplayGeometry.prototype()
    if args.small:
        geometry = geometry.replace(display_width_px=160, display_height_px=90, name="small")
    run_batch_benchmark(args.out, panels=args.panels, spec=spec, geometry=geometry,
                        rounds=args.rounds, baseline=args.baseline, notes=args.note,
                        progress=lambda name: print(f"running {name} ...", file=sys.stderr))
    print((args.out / "batch.md").read_text())
