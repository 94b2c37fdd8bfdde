"""The native SART kernel against scipy, torch and the memory floor, in one run.

``python benchmarks/native_kernel.py [--quick]`` times one RGB SART iteration (eq. S.5, S.6, then
clamp and fix) on the prototype's P at 4x retina, for the centred pupil and the 9-pupil eye box
(``--quick``: the centred pupil only, fewer repeats), by

- the native kernel (:class:`solvers.native.SARTPlan`: two fused row-parallel passes over P and
  P^T), on each instruction set the CPU has and on 1 and 2 threads;
- a straightforward scipy transcription (:func:`defectfix.bench.speed.scipy_sart_iteration`);
- the fused torch step (:class:`solvers.kernels.SARTKernel`) when torch is installed;
- the memory floor: bytes one iteration must move (P and P^T on the reached columns, the
  vectors; :func:`defectfix.bench.speed.floor_bytes`) over the one-thread read bandwidth of a
  large NumPy sum measured in the same run.

Every variant works on the reached columns only (the compacted P) and the variants are timed
interleaved, round by round (median of the rounds), so the ratios hold on a shared machine.
It also reports how far the native iterate is from scipy's after 20 iterations.

Writes ``benchmarks/results/native_kernel.csv`` and ``native_kernel.md`` and prints the table.
"""

from __future__ import annotations

import argparse
import csv
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from defectfix.bench.speed import _interleaved, floor_bytes, read_bandwidth, scipy_sart_iteration, scipy_sart_weights
from defectfix.optics import DisplayGeometry
from defectfix.projection import build_eyebox_projection, build_projection
from solvers import native
from solvers.kernels import compact_columns

RESULTS = Path(__file__).resolve().parent / "results"
RETINA = 4.0
AGREEMENT_ITERATIONS = 20


def prototype_matrix(pupils: int) -> sp.csr_array:
    """The prototype's P at 4x retina for 1 pupil (centred) or a K-pupil eye-box stack."""
    geometry = DisplayGeometry.prototype()
    if pupils == 1:
        return sp.csr_array(build_projection(geometry, retina_oversample=RETINA).matrix)
    stack = build_eyebox_projection(geometry, pupils=pupils, retina_oversample=RETINA,
                                    weights=np.full(pupils, 1.0 / pupils))
    return sp.csr_array(stack.matrix)


def _torch_kernel(matrix, target, mask, values):
    """A :class:`solvers.kernels.SARTKernel` step on ``matrix``, or None without torch."""
    from solvers.kernels import SARTKernel, fast_operator, torch_available

    if not torch_available():
        return None
    import solvers

    kernel = SARTKernel(solvers.Problem(fast_operator(matrix, backend="torch"), target, mask, values))
    x = kernel.start()
    return lambda: kernel.step(x)


def bench_problem(pupils: int, *, repeats: int, bandwidth: float) -> tuple[list[dict], dict]:
    matrix, _ = compact_columns(prototype_matrix(pupils).astype(np.float32))
    matrix = sp.csr_array(matrix)
    rows, cols = matrix.shape
    rng = np.random.default_rng(0)
    panel = rng.random((cols, 3), dtype=np.float32)
    mask = rng.random((cols, 3)) < 0.003
    values = np.where(rng.random((cols, 3)) < 0.5, 0.0, 1.0).astype(np.float32)
    target = (matrix @ panel).astype(np.float32)
    w, v = scipy_sart_weights(matrix)
    x0 = np.where(mask, values, 0.0).astype(np.float32)

    t0 = time.perf_counter()
    op = native.NativeCSR(matrix)
    setup_s = time.perf_counter() - t0
    plan = op.sart(target, row_weights=w, step=v, fixed_mask=mask, fixed_values=values)
    plan.start(x0)

    def native_step(isa, threads):
        def step():
            native.set_isa(isa)
            native.set_threads(threads)
            plan.step()
        return step

    variants = {("scipy", "-", 1): lambda: scipy_sart_iteration(matrix, x0, target, w, v, mask, values)}
    for isa in native.isas():
        for threads in (1, 2):
            variants[("native", isa, threads)] = native_step(isa, threads)
    torch_step = _torch_kernel(matrix, target, mask, values)
    if torch_step is not None:
        import torch

        variants[("torch SARTKernel", "-", torch.get_num_threads())] = torch_step
    times = _interleaved(variants, repeats)

    floor = floor_bytes(matrix, channels=3)
    floor_s = floor["total"] / bandwidth
    scipy_s = times[("scipy", "-", 1)]
    label = "1 pupil" if pupils == 1 else f"{pupils} pupils"
    table = [{"problem": label, "rows": rows, "reached_columns": cols, "nnz": int(matrix.nnz),
              "variant": "memory floor (1 thread)", "isa": "-", "threads": 1, "ms": 1e3 * floor_s,
              "x_floor": 1.0, "speedup_vs_scipy": scipy_s / floor_s}]
    for (name, isa, threads), seconds in times.items():
        table.append({"problem": label, "rows": rows, "reached_columns": cols, "nnz": int(matrix.nnz),
                      "variant": name, "isa": isa, "threads": threads, "ms": 1e3 * seconds,
                      "x_floor": seconds / floor_s, "speedup_vs_scipy": scipy_s / seconds})

    # agreement: 20 iterations from the same start, native (default settings) against scipy
    native.set_isa("auto")
    native.set_threads(None)
    plan.start(x0)
    plan.run(AGREEMENT_ITERATIONS)
    reference = x0
    for _ in range(AGREEMENT_ITERATIONS):
        reference = scipy_sart_iteration(matrix, reference, target, w, v, mask, values)
    extra = {"problem": label, "setup_s": setup_s, "floor_bytes": floor["total"], "native_bytes": op.nbytes,
             "max_abs_diff_vs_scipy": float(np.max(np.abs(plan.x - reference))),
             "torch": torch_step is not None}
    return table, extra


def _markdown(table, extras, meta) -> str:
    lines = [
        "# Native SART kernel: one RGB SART iteration (ms)",
        "",
        f"Command: `{meta['command']}`. Machine: {meta['machine']}; {meta['cores']} usable cores, load "
        f"average {meta['load_before']} before and {meta['load_after']} after (a shared machine: ratios of "
        "one run, variants interleaved, median of "
        f"{meta['repeats']} rounds). Read bandwidth (NumPy sum of {meta['bw_array_mib']} MiB, 1 thread): "
        f"{meta['bandwidth'] / 1e9:.2f} GB/s. Prototype P at {RETINA:g}x retina, compacted to the reached "
        "columns; 0.3% of the entries fixed; bounds [0, 1].",
        "",
        "| problem | variant | isa | threads | ms / iteration | x floor | speed-up vs scipy |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in table:
        lines.append(f"| {row['problem']} | {row['variant']} | {row['isa']} | {row['threads']} | {row['ms']:.2f} | "
                     f"{row['x_floor']:.2f} | {row['speedup_vs_scipy']:.1f} |")
    lines += ["", "| problem | rows | reached columns | nnz | NativeCSR set-up (P^T) s | bytes of P + P^T stored | "
              f"max abs diff vs scipy after {AGREEMENT_ITERATIONS} iterations |", "|---|---|---|---|---|---|---|"]
    for extra in extras:
        row = next(r for r in table if r["problem"] == extra["problem"])
        lines.append(f"| {extra['problem']} | {row['rows']:,} | {row['reached_columns']:,} | {row['nnz']:,} | "
                     f"{extra['setup_s']:.3f} | {extra['native_bytes'] / 2**20:.1f} MiB | "
                     f"{extra['max_abs_diff_vs_scipy']:.2e} |")
    if not all(extra["torch"] for extra in extras):
        lines += ["", "torch is not installed here: the torch SARTKernel row is left out "
                  "(`pip install -e '.[fast]'` adds it)."]
    lines += ["", "The floor counts P and P^T (values, int32 indices, row pointers) once each and the vectors "
              "(x in and out, r, w o (P x - r), w, v) once each, over the one-thread read bandwidth; a "
              "2-thread kernel can go below it when the two cores have more bandwidth than one.", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="the centred pupil only, 5 rounds")
    parser.add_argument("--repeats", type=int, default=None, help="timing rounds (default 15, --quick 5)")
    parser.add_argument("--out", type=Path, default=RESULTS, help="directory of the CSV and Markdown files")
    args = parser.parse_args(argv)
    if not native.available():
        print(f"native kernels not built: {native.unavailable_reason()}", file=sys.stderr)
        return 1
    repeats = args.repeats or (5 if args.quick else 15)
    pupil_counts = (1,) if args.quick else (1, 9)
    load_before = " / ".join(f"{x:.2f}" for x in os.getloadavg())
    bw = read_bandwidth(256 * 2**20, repeats=repeats)
    table, extras = [], []
    for pupils in pupil_counts:
        rows, extra = bench_problem(pupils, repeats=repeats, bandwidth=bw["numpy"])
        table += rows
        extras.append(extra)
    meta = {"command": "python benchmarks/native_kernel.py" + (" --quick" if args.quick else ""),
            "machine": f"{platform.processor() or platform.machine()} ({platform.platform()})",
            "cores": len(os.sched_getaffinity(0)), "load_before": load_before,
            "load_after": " / ".join(f"{x:.2f}" for x in os.getloadavg()), "repeats": repeats,
            "bandwidth": bw["numpy"], "bw_array_mib": bw["array_bytes"] // 2**20}
    args.out.mkdir(parents=True, exist_ok=True)
    with open(args.out / "native_kernel.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(table[0]))
        writer.writeheader()
        for row in table:
            writer.writerow({k: (f"{v:.4g}" if isinstance(v, float) else v) for k, v in row.items()})
    markdown = _markdown(table, extras, meta)
    (args.out / "native_kernel.md").write_text(markdown)
    print(markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
