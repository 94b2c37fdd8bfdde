"""``defectfix bench speed``: the SART kernel against scipy, ASTRA and the memory floor, the P
builder, the correction time and memory, and the scaling over the eye box.

Everything runs in one call, so the ratios hold even though the machine is shared (absolute
times move with the load; every time is the median of several repeats, and the variants of one
table are timed interleaved, round by round, so that a burst of load hits them all alike).

Sections (all written to ``speed.md``; tables also to CSV, the plot to PNG):

- **kernel**: one RGB SART iteration on the same P (prototype, 4x retina, 1, 9 and 25 pupils;
  ``--quick``: 2x retina, 1 and 9) by a straightforward ``scipy.sparse`` transcription of eq.
  S.5 (the baseline a user would write), through the public ``solvers.solve`` on a plain scipy P
  (per iteration: the marginal cost; and one whole 1-iteration solve), by the fused native step
  (:class:`solvers.kernels.SARTKernel` on the native backend: every ISA, all threads and one),
  by the torch fused kernel, by ASTRA toolbox 2.5's CPU SIRT on 3 channels (the peer; the
  optional ``bench`` extra, skipped with a note when missing), and the 1-thread memory floor.
- **floor**: bytes one iteration must move (P and P^T on the reached columns, each once: values,
  column indices, row pointers; and the vectors, each once: x in, x out, r, w o (P x - r), w, v)
  read by a one-thread NumPy sum of an array that large, timed in the same rounds as the
  variants (so under the same load of a shared machine).
- **correction**: a prototype panel (bundled image, simulated 10x ISO class IV map, target 'panel'),
  P cached, 1 and 25 pupils: the iterations each solver (pg with its default POGM momentum,
  pg with FISTA, SART) needs to come within 0.1 dB of the reference optimum's retinal PSNR,
  then the time of a plain ``solvers.solve`` for that many (median of 3); peak memory against
  the bytes of P plus P^T.
- **scaling**: pupil positions (prototype, 4x retina, 1 / 9 / 25 pupils; ``--quick``: 2x, 1 / 9)
  -> nnz, P build time, rays/s, iteration time, peak memory (each case in a fresh process, so
  its peak is its own).
"""

from __future__ import annotations

import csv
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

__all__ = ["run_speed_benchmark", "read_bandwidth", "scipy_sart_iteration"]

_PSNR_MARGIN_DB = 0.1
_CLASS_IV_MULTIPLIER = 10.0
_GIB = 1024 ** 3


# ------------------------------------------------------------------------------ measurement helpers


def _rss_bytes(field: str = "VmRSS") -> int:
    """Resident (``VmRSS``) or peak resident (``VmHWM``) bytes of this process (Linux)."""
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith(field + ":"):
                return int(line.split()[1]) * 1024
    return 0


def _reset_peak() -> None:
    """Restart the peak-RSS counter at the current RSS (Linux >= 4.0, ``clear_refs`` 5)."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:  # pragma: no cover - then the peak covers the whole process
        pass


def _median_seconds(fn, repeats: int, *, warmup: int = 1) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def _interleaved(fns: dict, repeats: int) -> dict:
    """Median seconds of each callable, timed round by round (one call of each per round, after
    one warm-up call of each)."""
    for fn in fns.values():
        fn()
    times = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - start)
    return {name: statistics.median(t) for name, t in times.items()}


def read_bandwidth(nbytes: int = _GIB, *, repeats: int = 5) -> dict:
    """Read bandwidth (bytes/s) of a large float32 array sum: NumPy (one thread) and torch (all
    threads, when installed); ``best`` is the larger, the one the floor uses."""
    a = np.ones(nbytes // 4, dtype=np.float32)
    out = {"array_bytes": a.nbytes, "numpy": a.nbytes / _median_seconds(a.sum, repeats)}
    try:
        import torch

        t = torch.from_numpy(a)
        out["torch"] = a.nbytes / _median_seconds(t.sum, repeats)
        out["torch_threads"] = torch.get_num_threads()
    except ImportError:
        pass
    out["best"] = max(out.get("torch", 0.0), out["numpy"])
    return out


def _csr_bytes(matrix) -> int:
    return int(matrix.data.nbytes + matrix.indices.nbytes + matrix.indptr.nbytes)


def _p_plus_pt_bytes(matrix) -> int:
    """Bytes of a CSR ``P`` and of its CSR transpose (values, indices, row pointers)."""
    p = _csr_bytes(matrix)
    return 2 * p - matrix.indptr.nbytes + (matrix.shape[1] + 1) * matrix.indptr.itemsize


def floor_bytes(compact, channels: int = 3) -> dict:
    """Bytes one SART iteration must move on ``compact``, a P without unreached columns (see the
    module doc), e.g. ``operator.compacted()[0].matrix``."""
    M, n = compact.shape
    p = _csr_bytes(compact)
    pt = _p_plus_pt_bytes(compact) - p
    vectors = 4 * (2 * n * channels + 2 * M * channels + M + n)
    return {"P": p, "PT": pt, "vectors": vectors, "total": p + pt + vectors, "n_used": int(n), "rows": int(M)}


# ------------------------------------------------------------------------------ the baseline


def scipy_sart_weights(matrix):
    """``w`` (M, 1) and ``v`` (N, 1) of eq. S.6 for the baseline, float32, 0 for empty lines."""
    rows = np.asarray(matrix.sum(axis=1)).reshape(-1, 1)
    cols = np.asarray(matrix.sum(axis=0)).reshape(-1, 1)
    with np.errstate(divide="ignore"):
        w = np.where(rows > 0, 1.0 / rows, 0.0).astype(np.float32)
        v = np.where(cols > 0, 1.0 / cols, 0.0).astype(np.float32)
    return w, v


def scipy_sart_iteration(matrix, m, target, w, v, fixed_mask, fixed_values):
    """One SART iteration as a user would write it with scipy (eq. S.5, then clamp and fix)."""
    m = m - v * (matrix.T @ (w * (matrix @ m - target)))
    m = np.clip(m, 0.0, 1.0)
    m[fixed_mask] = fixed_values[fixed_mask]
    return m


# ------------------------------------------------------------------------------ problem set-up


def _geometry(panel: str):
    from ..optics import DisplayGeometry

    prototype = DisplayGeometry.prototype()
    if panel == "prototype":
        return prototype
    if panel == "4k":  # 3840 x 2160 at 5 um behind the prototype's lens array and eye
        return prototype.replace(display_width_px=3840, display_height_px=2160, display_width_mm=19.2,
                                 display_height_mm=10.8, name="4k-5um")
    raise ValueError(f"unknown panel {panel!r}")


def _eyebox(panel: str, retina: float, pupils: int, *, cache=False, cache_dir=None):
    from ..projection import build_eyebox_projection

    return build_eyebox_projection(_geometry(panel), pupils=pupils, retina_oversample=retina,
                                   weights=np.full(pupils, 1.0 / pupils), cache=cache, cache_dir=cache_dir)


def _panel_problem(geometry, seed: int = 0):
    """View, panel m0 (N, 3), 10x class IV defect mask / values (N, 3)."""
    from ..defects import DefectMap
    from ..images import test_image
    from ..resample import resample_view

    view = test_image("astronaut", aspect=geometry.display_width_mm / geometry.display_height_mm)
    panel = resample_view(view, geometry).reshape(-1, 3)
    defects = DefectMap.simulate(geometry.display_width_px, geometry.display_height_px,
                                 density_multiplier=_CLASS_IV_MULTIPLIER, seed=seed)
    return panel, defects.fixed_mask.reshape(-1, 3), defects.fixed_values.reshape(-1, 3).astype(np.float32)


# ------------------------------------------------------------------------------ kernel table

FUSED_NATIVE = "fused native step (SARTKernel, native, {threads} threads, {isa})"
PUBLIC_API = "solvers.solve(Problem(P, ...), 'sart') on a scipy P (public API), per iteration"
PUBLIC_SOLVE = "the same, one whole solve of 1 iteration (per-solve cost: start, compaction, final evaluation)"
PG_API = "solvers.solve(Problem(P, ...), 'pg') on a scipy P (accelerated projected gradient, POGM), per iteration"
PG_SOLVE = "the same, one whole solve of 1 iteration (pg)"
ASTRA = "ASTRA toolbox 2.5 CPU SIRT, 3 channels (the peer)"
FLOOR = "memory floor, 1 thread (NumPy sum over the same bytes, in this run)"
BASELINE = "scipy baseline (eq. S.5 on full P)"


def astra_available() -> bool:
    """Whether the ASTRA toolbox imports (the optional ``bench`` extra: astra-toolbox 2.5.0)."""
    try:
        import astra  # noqa: F401
    except ImportError:
        return False
    return True


class AstraSIRT:
    """ASTRA toolbox's CPU SIRT on a sparse-matrix projector, one run per channel: the peer.

    Its update is eq. S.5 with row and column sums (``x += C P^T R (r - P x)``, clamped to
    [0, 1] with ``MinConstraint`` / ``MaxConstraint``); it has no fixed pixels. The volume is
    the full panel (ASTRA iterates every column).
    """

    def __init__(self, matrix, target, height: int, width: int):
        import astra

        self._astra = astra
        M, N = matrix.shape
        self._matrix_id = astra.matrix.create(matrix)
        proj_geom = astra.create_proj_geom("sparse_matrix", 1.0, M, np.array([0.0]), self._matrix_id)
        vol_geom = astra.create_vol_geom(height, width)
        self._projector = astra.create_projector("sparse_matrix", proj_geom, vol_geom)
        self._data, self._algorithms = [], []
        for c in range(target.shape[1]):
            sino = astra.data2d.create("-sino", proj_geom, np.ascontiguousarray(target[:, c]).reshape(1, M))
            rec = astra.data2d.create("-vol", vol_geom, 0.0)
            cfg = astra.astra_dict("SIRT")
            cfg.update(ProjectorId=self._projector, ProjectionDataId=sino, ReconstructionDataId=rec,
                       option={"MinConstraint": 0.0, "MaxConstraint": 1.0})
            self._data += [sino, rec]
            self._algorithms.append(astra.algorithm.create(cfg))

    def iterate(self, iterations: int = 1) -> None:
        for algorithm in self._algorithms:
            self._astra.algorithm.run(algorithm, iterations)

    def close(self) -> None:
        astra = self._astra
        for algorithm in self._algorithms:
            astra.algorithm.delete(algorithm)
        astra.data2d.delete(self._data)
        astra.projector.delete(self._projector)
        astra.matrix.delete(self._matrix_id)


def _with_native(fn, *, threads=None, isa=None):
    """``fn`` run under other native settings (restored after each call)."""
    from solvers import native

    def run():
        before = native.threads(), native.isa()
        try:
            if threads is not None:
                native.set_threads(threads)
            if isa is not None:
                native.set_isa(isa)
            return fn()
        finally:
            native.set_threads(before[0])
            native.set_isa(before[1])

    return run


def kernel_table(matrix, *, repeats: int, bandwidth: float, label: str, panel_shape: tuple,
                 public_iterations: int = 10, agreement: bool = False) -> list[dict]:
    """Per-iteration times of every variant on ``matrix`` (interleaved) against the floor.

    The floor is measured with the variants: a one-thread NumPy sum over an array as large as
    the bytes one iteration must move (``floor_bytes``), timed round by round with them. With
    ``agreement`` the public API's iterate after 20 iterations is compared with SART on scipy.
    """
    import scipy.sparse as sp

    import solvers
    from solvers import native
    from solvers.kernels import SARTKernel, compact_problem, fast_operator, torch_available

    matrix = sp.csr_array(matrix, dtype=np.float32)
    M, N = matrix.shape
    rng = np.random.default_rng(0)
    panel = rng.random((N, 3), dtype=np.float32)
    mask = rng.random((N, 3)) < 0.003
    values = np.where(rng.random((N, 3)) < 0.5, 0.0, 1.0).astype(np.float32)
    target = (matrix @ panel).astype(np.float32)
    start = np.where(mask, values, 0.5 * panel)

    w, v = scipy_sart_weights(matrix)
    state = {"m": start.copy()}

    def baseline():
        state["m"] = scipy_sart_iteration(matrix, state["m"], target, w, v, mask, values)

    variants = {BASELINE: (baseline, 1)}
    # The public API on the caller's plain scipy P: wrapping, compaction, P^T, the native layout
    # and the weights are made once per matrix (the warm-up call), then every solve reuses them.
    public = solvers.Problem(matrix, target, mask, values)
    variants[PUBLIC_API] = (lambda: solvers.solve(public, "sart", x0=start, max_iter=public_iterations + 1,
                                                  tol=0.0), 1)
    variants[PUBLIC_SOLVE] = (lambda: solvers.solve(public, "sart", x0=start, max_iter=1, tol=0.0), 1)
    variants[PG_API] = (lambda: solvers.solve(public, "pg", x0=start, max_iter=public_iterations + 1,
                                              tol=0.0), 1)
    variants[PG_SOLVE] = (lambda: solvers.solve(public, "pg", x0=start, max_iter=1, tol=0.0), 1)
    op = fast_operator(matrix)
    compact, compaction = compact_problem(solvers.Problem(op, target, mask, values))
    floor = floor_bytes(compact.operator.matrix)
    floor_array = np.ones(floor["total"] // 4, dtype=np.float32)
    if op.backend == "native":
        kernel = SARTKernel(compact)
        x = kernel.start(compaction.restrict(start))
        step = lambda: kernel.step(x)  # noqa: E731
        cores = native.threads()
        for isa in native.isas()[::-1]:
            variants[FUSED_NATIVE.format(threads=cores, isa=isa)] = (_with_native(step, isa=isa), 1)
        if cores > 1:
            variants[FUSED_NATIVE.format(threads=1, isa=native.isa())] = (_with_native(step, threads=1), 1)
    if torch_available():
        tkernel = SARTKernel(compact_problem(solvers.Problem(op.with_backend("torch"), target, mask, values))[0])
        xt = tkernel.start(compaction.restrict(start))
        variants["fused SARTKernel.step (torch CSR, compacted)"] = (lambda: tkernel.step(xt), 1)
    peer = None
    if astra_available():
        peer = AstraSIRT(matrix, target, panel_shape[0], panel_shape[1])
        variants[ASTRA] = (peer.iterate, 1)
    variants[FLOOR] = (floor_array.sum, 1)
    try:
        times = _interleaved({name: fn for name, (fn, _) in variants.items()}, repeats)
    finally:
        if peer is not None:
            peer.close()
    times = {name: t / variants[name][1] for name, t in times.items()}
    # per iteration: the marginal cost of `public_iterations` more iterations in one solve
    times[PUBLIC_API] = max(times[PUBLIC_API] - times[PUBLIC_SOLVE], 0.0) / public_iterations
    times[PG_API] = max(times[PG_API] - times[PG_SOLVE], 0.0) / public_iterations
    diff = None
    if agreement:
        on_scipy = solvers.Problem(solvers.SparseOperator(matrix, backend="scipy"), target, mask, values)
        reference = solvers.solve(on_scipy, "sart", x0=start, max_iter=20, tol=0.0).x
        diff = float(np.abs(solvers.solve(public, "sart", x0=start, max_iter=20, tol=0.0).x - reference).max())
    floor_s = times[FLOOR]
    base = times[BASELINE]
    astra_s = times.get(ASTRA)
    rows = [{"problem": label, "variant": name, "nnz": int(matrix.nnz), "ms": 1e3 * t,
             "speedup_vs_baseline": base / t, "x_floor": t / floor_s, "floor_ms": 1e3 * floor_s,
             "vs_astra": (astra_s / t) if astra_s else None,
             "floor_bytes": floor["total"], "bandwidth_floor_ms": 1e3 * floor["total"] / bandwidth,
             "max_diff_vs_scipy_20": diff if name == PUBLIC_API else None}
            for name, t in times.items()]
    if not astra_available():
        rows.append({"problem": label, "variant": ASTRA, "nnz": int(matrix.nnz),
                     "skipped": "astra-toolbox is not installed (pip install 'defectfix[bench]')"})
    return rows


# ------------------------------------------------------------------------------ worker processes


def _worker(task: dict) -> dict:
    """One measurement in a fresh process (its peak memory is its own); see the callers."""
    import solvers.kernels  # noqa: F401  (before torch: it sets torch's OpenMP wait policy)

    try:
        import torch  # noqa: F401  (imported before the baseline, so its own memory does not count)
    except ImportError:
        pass
    if task["kind"] == "scaling":
        return _scaling_case(task)
    if task["kind"] == "correction":
        return _correction_case(task)
    raise ValueError(task["kind"])


def _worker_main() -> None:  # pragma: no cover - run in a child process
    task = json.loads(sys.argv[1])
    print("RESULT " + json.dumps(_worker(task)), flush=True)


def _run_worker(task: dict, timeout: float) -> dict:
    code = "from defectfix.bench.speed import _worker_main; _worker_main()"
    try:
        done = subprocess.run([sys.executable, "-c", code, json.dumps(task)], capture_output=True,
                              text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout:.0f} s"}
    for line in done.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[7:])
    tail = (done.stderr or done.stdout).strip().splitlines()[-1:] or ["no output"]
    return {"error": f"exit {done.returncode}: {tail[0][:200]}"}


def _scaling_case(task: dict) -> dict:
    from solvers.kernels import SARTKernel

    import solvers

    from ..pipeline import solver_operator

    base = _rss_bytes()
    _reset_peak()
    start = time.perf_counter()
    eyebox = _eyebox(task["panel"], task["retina"], task["pupils"])
    build = time.perf_counter() - start
    P = eyebox.matrix
    sampling = eyebox.samplings[0]
    rays = P.shape[0] * sampling.pupil_samples
    start = time.perf_counter()
    op = solver_operator(eyebox)
    setup = time.perf_counter() - start
    N = P.shape[1]
    compact_op, compaction = op.compacted()
    panel = compaction.restrict(np.random.default_rng(0).random((N, 3), dtype=np.float32))
    kernel = SARTKernel(solvers.Problem(compact_op, compact_op.matvec(panel), None, None))
    x = kernel.start(panel * 0.5)
    iteration = _median_seconds(lambda: kernel.step(x), task["repeats"])
    floor = floor_bytes(kernel.problem.operator.matrix)
    return {"panel": task["panel"], "retina": task["retina"], "pupils": task["pupils"],
            "rows": int(P.shape[0]), "columns": int(N),
            "columns_reached": solvers.ColumnCompaction.of(P).n_used,
            "nnz": int(P.nnz), "build_s": build, "rays": int(rays), "rays_per_s": rays / build,
            "operator_setup_s": setup, "iteration_ms": 1e3 * iteration,
            "floor_ms": 1e3 * floor["total"] / task["bandwidth"],
            "p_plus_pt_gib": (floor["P"] + floor["PT"]) / _GIB,
            "peak_gib": (_rss_bytes("VmHWM") - base) / _GIB}


def _lit_rows(eyebox) -> np.ndarray:
    """Retinal samples whose whole pupil sees the display (unscaled row sum >= 0.99)."""
    scale = np.repeat(np.sqrt(eyebox.weights), eyebox.rows_per_pupil)
    sums = np.asarray(eyebox.matrix.sum(axis=1)).ravel()
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(scale > 0, sums / scale, 0.0) >= 0.99


# the correction table's rows: label -> (method, options of solvers.solve)
CORRECTION_SOLVERS = {"pg": ("pg", {}), "pg (momentum='fista')": ("pg", {"momentum": "fista"}),
                      "sart": ("sart", {})}


def _correction_case(task: dict) -> dict:
    """Correct one panel with each solver, P cached: iterations to within 0.1 dB of the
    reference optimum (from a run with a measuring callback), then the time of a plain
    ``solvers.solve`` for that many iterations (no callback; median of 3); peak memory."""
    import solvers

    from ..metrics import psnr
    from ..pipeline import solver_operator
    from ..projection import release_freed_memory

    geometry = _geometry(task["panel"])
    panel, mask, values = _panel_problem(geometry)
    x0 = np.where(mask, values, panel)
    release_freed_memory()  # so that the base is what is live, not heap the set-up freed
    base = _rss_bytes()
    _reset_peak()
    start = time.perf_counter()
    eyebox = _eyebox(task["panel"], task["retina"], task["pupils"], cache=True, cache_dir=task["cache_dir"])
    load = time.perf_counter() - start
    start = time.perf_counter()
    op = solver_operator(eyebox)
    target = op.matvec(panel)
    problem = solvers.Problem(op, target, mask, values, copy=False)  # as correct_panel makes it
    methods = {label: CORRECTION_SOLVERS[label] for label in task["methods"]
               if CORRECTION_SOLVERS[label][0] in solvers.available()}

    def solve(label, **kwargs):
        method, options = methods[label]
        return solvers.solve(problem, method=method, x0=x0, tol=0.0, **options, **kwargs)

    # Once per operator (what P cached means for a service or a batch): P^T, compaction, the
    # native layout, SART's weights, PG's Lipschitz constant.
    for label in methods:
        solve(label, max_iter=1)
    setup = time.perf_counter() - start
    peak = _rss_bytes("VmHWM") - base
    lit = _lit_rows(eyebox)
    scale = np.repeat(np.sqrt(eyebox.weights), eyebox.rows_per_pupil)[:, None]
    unscale = np.where(scale > 0, scale, 1)
    truth = (target / unscale)[lit]

    def quality(x):
        return psnr(truth, (op.matvec(np.ascontiguousarray(x, dtype=np.float32)) / unscale)[lit])

    curves = {}
    for label in methods:
        curve = []
        solve(label, max_iter=task["iterations"],
              callback=lambda info, curve=curve: curve.append((info["iteration"], quality(info["x"]))))
        curves[label] = curve
    reference = solvers.solve(problem, method="pg", x0=x0, max_iter=task["reference_iterations"], tol=0.0)
    reference_db = max(quality(reference.x), max(db for curve in curves.values() for _, db in curve))
    out = {"panel": task["panel"], "retina": task["retina"], "pupils": task["pupils"], "nnz": int(eyebox.matrix.nnz),
           "load_s": load, "setup_s": setup, "defective_db": quality(x0), "reference_db": reference_db,
           "reference": f"pg (POGM, native, float32), {task['reference_iterations']} iterations, or the best any run reached",
           # P + P^T from P's arrays (values, indices, row pointers), without building P^T here
           "p_plus_pt_gib": _p_plus_pt_bytes(op.matrix) / _GIB, "backend": op.backend, "solvers": {}}
    # the peak below is the correction's: drop what only measured quality (a float64 retinal
    # truth and scales of 4.9 M rows on the eye box, the reference run's state)
    del truth, scale, unscale, lit, reference, quality
    _reset_peak()
    for label, curve in curves.items():
        hit = next((k for k, db in curve if db >= reference_db - _PSNR_MARGIN_DB), None)
        timed = None
        if hit is not None:  # one untimed solve first: the solvers share one plan per problem
            solve(label, max_iter=1)
            timed = statistics.median(_timed(lambda: solve(label, max_iter=hit)) for _ in range(3))
        out["solvers"][label] = {"iterations_to_target": hit, "seconds_to_target": timed,
                                  "best_db": max(db for _, db in curve), "iterations_run": len(curve)}
    out["peak_gib"] = max(peak, _rss_bytes("VmHWM") - base) / _GIB
    out["held_mib"] = _held_bytes(problem, solvers.solve(problem, method="pg", x0=x0, max_iter=1, tol=0.0))
    return out


def _held_bytes(problem, result) -> dict:
    """MiB of what a finished pg correction holds, by part (the profile of its peak memory)."""
    op = problem.operator
    reduced, compaction = op.compacted()
    plan = result.state.plan
    plan_arrays = {id(a): a for a in vars(plan).values() if isinstance(a, np.ndarray)} if plan else {}
    plan_arrays.pop(id(problem.target), None)  # a plan reads the problem's target where it is
    subproblem = result.state.subproblem
    parts = {
        "P and P^T": op.nbytes,
        "compacted P's column indices": 0 if compaction.is_identity else reduced.matrix.indices.nbytes,
        "the plan's vectors": sum(a.nbytes for a in plan_arrays.values() if a.base is None),
        "the problem's target, mask and fixed values": sum(
            a.nbytes for a in (problem.target, problem.fixed_mask, problem.fixed_values, problem.free_mask)),
        "the start and the result (panel-sized)": subproblem.template.nbytes + np.asarray(result.x).nbytes,
    }
    if not compaction.is_identity:
        parts["the restricted problem's arrays"] = sum(
            a.nbytes for a in (subproblem.problem.fixed_mask, subproblem.problem.fixed_values,
                               subproblem.problem.free_mask))
    return {k: v / 2**20 for k, v in parts.items()}


def _timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


# ------------------------------------------------------------------------------ the benchmark


def _builder_rates(repeats: int, *, rotated: bool = True) -> list[dict]:
    """Rays per second of the P builder on the prototype (in this process, median of repeats)."""
    from ..projection import build_projection

    rows = []
    cases = [("prototype, 4x retina, centred pupil", _geometry("prototype"), {}),
             ("prototype, 4x retina, off-centre pupil", _geometry("prototype"), {"pupil_offset_mm": (1.5, -1.0)}),
             ("prototype, 4x retina, defocused (250 mm)", _geometry("prototype"), {"accommodation_mm": 250.0})]
    if rotated:
        cases.append(("prototype, 4x retina, lens grid rotated 0.1 rad (full trace)",
                      _geometry("prototype").replace(microlens_rotation_rad=0.1), {}))
    for label, geometry, kwargs in cases:
        seconds = _median_seconds(lambda: build_projection(geometry, retina_oversample=4.0, cache=False, **kwargs),
                                  repeats)
        P = build_projection(geometry, retina_oversample=4.0, cache=False, **kwargs).matrix
        rays = P.shape[0] * 64
        rows.append({"case": label, "rays": rays, "nnz": int(P.nnz), "seconds": seconds, "rays_per_s": rays / seconds})
    return rows


def _native_settings() -> str:
    from solvers import native

    if not native.available():
        return f"native kernels not built ({native.unavailable_reason()})"
    return f"native kernels: {native.threads()} threads, ISA {native.isa()} (available: {', '.join(native.isas())})"


def run_speed_benchmark(out_dir: Path, *, quick: bool = False, repeats: int | None = None,
                        memory_budget_gib: float = 14.0, progress=None) -> dict:
    """Run every section and write ``speed[_quick].{md,png}``, ``speed[_quick]_*.csv``.

    Parameters
    ----------
    out_dir : Path
    quick : bool
        Prototype only, 2x retina, 1 and 9 pupils, fewer repeats: about a minute.
    repeats : int, optional
        Timed repeats per measurement (default 7, quick 3).
    memory_budget_gib : float
        Scaling cases whose estimated peak exceeds this are skipped (the reason is written).
    progress : callable(str), optional

    Returns
    -------
    dict
        Everything measured (also in the files).
    """
    import tempfile

    import solvers.kernels  # noqa: F401  (before torch: it sets torch's OpenMP wait policy)

    say = progress or (lambda text: None)
    repeats = repeats or (3 if quick else 7)
    load_before = os.getloadavg()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = "speed_quick" if quick else "speed"
    started = time.perf_counter()

    say("read bandwidth")
    bandwidth = read_bandwidth(256 * 1024 ** 2 if quick else _GIB, repeats=repeats)
    bw = bandwidth["best"]

    say("P builder throughput")
    builder = _builder_rates(repeats, rotated=not quick)

    kernel_rows = []
    height, width = _geometry("prototype").display_height_px, _geometry("prototype").display_width_px
    for retina, pupils in (((2.0, 1), (2.0, 9)) if quick else ((4.0, 1), (4.0, 9), (4.0, 25))):
        say(f"kernel table: prototype, {retina:g}x retina, {pupils} pupil(s)")
        P = _eyebox("prototype", retina, pupils).matrix
        kernel_rows += kernel_table(P, repeats=repeats, bandwidth=bw, panel_shape=(height, width),
                                    label=f"prototype, {retina:g}x retina, {pupils} pupil(s)",
                                    agreement=pupils == 1)
        del P

    corrections = []
    # (retina, pupils, iterations per solver, iterations of the reference optimum)
    cases = [(2.0, 1, 60, 300)] if quick else [(4.0, 1, 300, 1500), (4.0, 25, 200, 400)]
    with tempfile.TemporaryDirectory(prefix="defectfix-speed-") as cache_dir:
        for retina, pupils, iterations, reference_iterations in cases:
            say(f"correction: prototype, {retina:g}x retina, {pupils} pupil(s)")
            _eyebox("prototype", retina, pupils, cache=True, cache_dir=cache_dir)  # P cached
            task = {"kind": "correction", "panel": "prototype", "retina": retina, "pupils": pupils,
                    "cache_dir": cache_dir, "iterations": iterations, "methods": list(CORRECTION_SOLVERS),
                    "reference_iterations": reference_iterations}
            corrections.append({"task": task, **_run_worker(task, timeout=3000)})

    scaling = []
    grid = [("prototype", 2.0, 1), ("prototype", 2.0, 9)] if quick else \
        [("prototype", 4.0, k) for k in (1, 9, 25)]
    single = {}
    for panel, r, k in grid:
        say(f"scaling: {panel}, {r:g}x retina, {k} pupil(s)")
        row = {"panel": panel, "retina": r, "pupils": k}
        one = single.get((panel, r))
        # P, compact indices and P^T: 20 bytes per entry; targets (float32 + float64) and
        # buffers: 36 bytes per row; panel vectors: 48 bytes per column.
        estimate = (one["nnz"] * k * 20 + one["rows"] * k * 36 + one["columns"] * 48) / _GIB + 0.3 if one else None
        if estimate is not None and estimate > memory_budget_gib:
            row["skipped"] = (f"estimated peak {estimate:.1f} GiB ({one['nnz'] * k / 1e6:.0f} M entries at 20 "
                              f"bytes plus vectors) exceeds the {memory_budget_gib:g} GiB budget")
        else:
            result = _run_worker({"kind": "scaling", "panel": panel, "retina": r, "pupils": k,
                                  "repeats": max(3, repeats // 2), "bandwidth": bw}, timeout=3000)
            row.update(result)
            if k == 1 and "nnz" in result:
                single[(panel, r)] = result
        scaling.append(row)

    results = {"quick": quick, "repeats": repeats, "bandwidth": bandwidth, "builder": builder,
               "kernel": kernel_rows, "corrections": corrections, "scaling": scaling,
               "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}",
               "native": _native_settings(), "load_before": load_before, "load_after": os.getloadavg(),
               "seconds": time.perf_counter() - started}
    _write(out_dir, stem, results)
    return results


# ------------------------------------------------------------------------------ output


def _fmt(value, digits=2):
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def _targets(results: dict) -> list[tuple]:
    """(target, measured, met) rows of issue 13's targets (None: not measured here)."""
    rows = []
    kernel = {(r["problem"], r["variant"]): r for r in results["kernel"] if "ms" in r}
    problems = list(dict.fromkeys(r["problem"] for r in results["kernel"]))
    for problem in problems:
        public = kernel.get((problem, PUBLIC_API))
        if public is None:
            continue
        single = problem.endswith(" 1 pupil(s)")
        limit = 1.5 if single else 2.0
        rows.append((f"RGB SART iteration through the public solvers.solve, {problem}: <= {limit:g}x the "
                     "1-thread memory floor",
                     f"{public['x_floor']:.2f}x ({public['ms']:.2f} ms vs floor {public['floor_ms']:.2f} ms)",
                     public["x_floor"] <= limit))
        if single:
            astra = kernel.get((problem, ASTRA))
            rows.append((f"RGB SART iteration through the public solvers.solve, {problem}: >= 5x ASTRA SIRT "
                         "(3 channels)",
                         f"{public['vs_astra']:.1f}x ({public['ms']:.2f} ms vs {astra['ms']:.2f} ms)" if astra
                         else "ASTRA not installed", bool(astra) and public["vs_astra"] >= 5))
        if public.get("max_diff_vs_scipy_20") is not None:
            rows.append((f"agreement with the scipy path, {problem}: SART iterate after 20 iterations to 1e-5",
                         f"max abs difference {public['max_diff_vs_scipy_20']:.2e}",
                         public["max_diff_vs_scipy_20"] <= 1e-5))
    limits = {1: 0.3, 25: 10.0}
    for c in results["corrections"]:
        if "error" in c:
            rows.append((f"correction, {c['task']['pupils']} pupil(s)", c["error"], False))
            continue
        limit = limits.get(c["pupils"], 10.0)
        best = min(((m, s) for m, s in c["solvers"].items() if s["seconds_to_target"] is not None),
                   key=lambda ms: ms[1]["seconds_to_target"], default=None)
        label = (f"one prototype panel, 10x class IV, {c['pupils']} pupil(s), {c['retina']:g}x retina, to within "
                 f"0.1 dB of the reference optimum ({c['reference_db']:.2f} dB), P cached: < {limit:g} s")
        if best:
            m, s = best
            rows.append((label, f"{s['seconds_to_target']:.3f} s ({m}, {s['iterations_to_target']} iterations)",
                         s["seconds_to_target"] < limit))
        else:
            got = ", ".join(f"{m}: {s['best_db']:.2f} dB after {s['iterations_run']} it." for m, s in c["solvers"].items())
            rows.append((label, f"not reached; {got}", False))
        rows.append((f"peak memory of that correction ({c['pupils']} pupil(s)) <= 1.5x bytes of P + P^T "
                     f"({c['p_plus_pt_gib']:.3f} GiB)",
                     f"{c['peak_gib']:.3f} GiB = {c['peak_gib'] / c['p_plus_pt_gib']:.2f}x",
                     c["peak_gib"] <= 1.5 * c["p_plus_pt_gib"]))
    rows.append(("batch: >= 120 panels/min on 2 cores (prototype, 10x class IV, 30 SART iterations)",
                 "not measured by this benchmark: `defectfix bench batch`", None))
    centred = results["builder"][0]
    rows.append(("P builder: >= 20 M rays/s", f"{centred['rays_per_s'] / 1e6:.0f} M rays/s ({centred['case']})",
                 centred["rays_per_s"] >= 20e6))
    return rows


def _profile(results: dict) -> list[str]:
    """What separates each variant from the floor, in this run's numbers."""
    kernel = {(r["problem"], r["variant"]): r for r in results["kernel"] if "ms" in r}
    lines = []
    for problem in dict.fromkeys(r["problem"] for r in results["kernel"]):
        public, floor = kernel.get((problem, PUBLIC_API)), kernel.get((problem, FLOOR))
        fused = next((r for (p, v), r in kernel.items() if p == problem and v.startswith("fused native")), None)
        one = next((r for (p, v), r in kernel.items() if p == problem and v.startswith("fused native")
                    and "1 threads" in v), None)
        astra = kernel.get((problem, ASTRA))
        torch_row = kernel.get((problem, "fused SARTKernel.step (torch CSR, compacted)"))
        if not (public and floor and fused):
            continue
        parts = [f"**{problem}** (floor {floor['ms']:.2f} ms for {floor['floor_bytes'] / 1e6:.0f} MB):",
                 f"fused native step {fused['ms']:.2f} ms = {fused['x_floor']:.2f}x floor"]
        if one:
            parts.append(f"(on 1 thread {one['ms']:.2f} ms = {one['x_floor']:.2f}x: the second thread adds the "
                         "bandwidth its core can get on this shared machine)")
        solve = kernel.get((problem, PUBLIC_SOLVE))
        parts.append(f"; an iteration of the public solve costs {public['ms'] - fused['ms']:+.2f} ms against the "
                     f"fused step ({public['x_floor']:.2f}x floor): the loop's state and history (the iterate "
                     "stays in the plan's buffer; differences within a few tenths of a ms are this run's noise)")
        pg = kernel.get((problem, PG_API))
        if pg:
            parts.append(f"; an iteration of pg (POGM) costs {pg['ms']:.2f} ms ({pg['x_floor']:.2f}x the SART floor, "
                         f"{pg['ms'] / fused['ms']:.2f}x the fused SART step): the same two passes, with the momentum "
                         "(a read and a write of the previous primary iterate and projected point per column), the "
                         "change and the restart test inside the column pass; its solve takes the final objective "
                         "and KKT residual from the plan's residual (one P^T pass)")
        if solve:
            its = solve["ms"] / fused["ms"]
            parts.append(f"; each solve also pays {solve['ms']:.1f} ms once (= {its:.1f} fused steps: the projected "
                         "start and the map back on the full panel, the start's residual pass, one iteration, and the "
                         "final objective and KKT residual, a residual pass and a P^T pass in float32 with float64 "
                         "norms; the restricted problem and the plan buffers are reused, the Problem being the same)")
        if torch_row:
            parts.append(f"; torch {torch_row['ms']:.2f} ms ({torch_row['x_floor']:.2f}x): MKL's per-entry work and "
                         "four full elementwise passes")
        if astra:
            parts.append(f"; ASTRA {astra['ms']:.2f} ms ({astra['x_floor']:.2f}x): one channel per pass, so P and P^T "
                         "are read three times per RGB iteration, on one thread, over the full panel")
        lines.append(" ".join(parts) + ".")
        lines.append("")
    return lines


_SCALING_COLUMNS = ("panel", "retina", "pupils", "rows", "columns_reached", "nnz", "build_s", "rays_per_s",
                    "operator_setup_s", "iteration_ms", "floor_ms", "p_plus_pt_gib", "peak_gib", "skipped", "error")
_KERNEL_COLUMNS = ("problem", "variant", "nnz", "ms", "x_floor", "floor_ms", "vs_astra", "speedup_vs_baseline",
                   "floor_bytes", "bandwidth_floor_ms", "max_diff_vs_scipy_20", "skipped")


def _write_csv(path: Path, rows, columns):
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns, extrasaction="ignore")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: row.get(k, "") for k in columns})


def _plot(path: Path, results: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    done = [r for r in results["scaling"] if "nnz" in r]
    for panel, marker in (("prototype", "o"), ("4k", "s")):
        rows = sorted((r for r in done if r["panel"] == panel), key=lambda r: r["nnz"])
        if not rows:
            continue
        nnz = [r["nnz"] for r in rows]
        ax.loglog(nnz, [r["iteration_ms"] / 1e3 for r in rows], marker, ls="-", label=f"SART iteration, {panel}")
        ax.loglog(nnz, [r["build_s"] for r in rows], marker, ls="--", label=f"P build, {panel}")
        ax.loglog(nnz, [r["floor_ms"] / 1e3 for r in rows], marker, ls=":", mfc="none", label=f"memory floor, {panel}")
    ax.set_xlabel("nonzeros of P (stacked over pupils)")
    ax.set_ylabel("seconds")
    ax.set_title("Cost against nnz (retina 2x / 4x, 1 / 9 / 25 pupils)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _write(out_dir: Path, stem: str, results: dict) -> None:
    _write_csv(out_dir / f"{stem}_kernel.csv", results["kernel"], _KERNEL_COLUMNS)
    _write_csv(out_dir / f"{stem}_scaling.csv", results["scaling"], _SCALING_COLUMNS)
    _plot(out_dir / f"{stem}.png", results)
    bw = results["bandwidth"]
    lines = [
        "# Speed: SART kernel, memory floor, ASTRA, correction time, P builder, eye-box scaling",
        "",
        f"`defectfix bench speed{' --quick' if results['quick'] else ''}` on {results['machine']}; "
        f"{results['seconds']:.0f} s in all; {results['native']}. The machine is shared (load average "
        f"{' / '.join(f'{v:.1f}' for v in results['load_before'])} before, "
        f"{' / '.join(f'{v:.1f}' for v in results['load_after'])} after, on {os.cpu_count()} cores): every time "
        f"is the median of {results['repeats']} repeats, the variants of one table timed interleaved, round by "
        "round; compare ratios within this run.",
        "",
        f"Read bandwidth (sum of a {bw['array_bytes'] / _GIB:.2f} GiB float32 array): "
        f"NumPy {bw['numpy'] / 1e9:.1f} GB/s" + (f", torch ({bw.get('torch_threads')} threads) "
                                                  f"{bw['torch'] / 1e9:.1f} GB/s" if "torch" in bw else "")
        + "; the floor rows of the kernel table are measured directly, in the same rounds (bytes over the NumPy "
        "bandwidth: `bandwidth_floor_ms` in the CSV).",
        "",
        "Commands: `pip install -e '.[bench]'` (ASTRA toolbox 2.5.0, the peer; without it its rows are skipped "
        "with a note), then `defectfix bench speed" + (" --quick" if results["quick"] else "") + "` (or "
        "`python benchmarks/speed.py" + (" --quick" if results["quick"] else "") + "`).",
        "",
        "## Targets",
        "",
        "| target | measured | met |",
        "|---|---|---|",
    ]
    verdict = {True: "met", False: "**not met**", None: "-"}
    lines += [f"| {t} | {m} | {verdict[ok]} |" for t, m, ok in _targets(results)]
    lines += ["", "## One RGB SART iteration", "",
              "Floor: the bytes of P and P^T on the reached columns (values, int32 indices, row pointers) and of "
              "x in, x out, r, w o (P x - r), w, v, each once, read by a one-thread NumPy sum of an array of "
              "that size, timed in the same rounds as the variants (so under the same load). 'public API, per "
              "iteration' is the marginal cost of an iteration in `solvers.solve(Problem(P_scipy, r, mask, values), "
              "'sart')`: (time of an 11-iteration solve - time of a 1-iteration solve) / 10; the per-solve cost "
              "(projected start, restriction to the reached columns, plan buffers, final float64 objective and KKT "
              "residual) is the 1-iteration row. P^T, compaction, the native layout and the weights are made once "
              "per matrix, by the warm-up call.", "",
              "| problem | variant | nnz | ms | x floor | vs ASTRA | vs scipy baseline |",
              "|---|---|---|---|---|---|---|"]
    for r in results["kernel"]:
        if "ms" not in r:
            lines.append(f"| {r['problem']} | {r['variant']} | {r['nnz']:,} | skipped: {r['skipped']} | | | |")
            continue
        astra = f"{r['vs_astra']:.1f}x" if r.get("vs_astra") else "-"
        lines.append(f"| {r['problem']} | {r['variant']} | {r['nnz']:,} | {r['ms']:.2f} | {r['x_floor']:.2f} "
                     f"| {astra} | {r['speedup_vs_baseline']:.1f}x |")
    lines += ["", "### What separates each variant from the floor", ""] + _profile(results)
    lines += ["", "## P builder", "", "| case | rays | nnz | s | M rays/s |", "|---|---|---|---|---|"]
    lines += [f"| {r['case']} | {r['rays']:,} | {r['nnz']:,} | {r['seconds']:.3f} | {r['rays_per_s'] / 1e6:.0f} |"
              for r in results["builder"]]
    lines += ["", "## Correction of one panel (P cached)", ""]
    for c in results["corrections"]:
        if "error" in c:
            lines.append(f"- {c['task']['pupils']} pupil(s): {c['error']}")
            continue
        lines += [f"{c['pupils']} pupil(s), {c['retina']:g}x retina, {c['nnz']:,} nonzeros, {c['backend']} backend: "
                  f"P load {c['load_s']:.2f} s, set-up once per P (P^T, compaction where it pays, native layout, weights, "
                  f"Lipschitz constant) {c['setup_s']:.2f} s; uncorrected {c['defective_db']:.2f} dB, "
                  f"reference optimum {c['reference_db']:.2f} dB ({c['reference']}); peak memory "
                  f"{c['peak_gib']:.3f} GiB for P + P^T of {c['p_plus_pt_gib']:.3f} GiB. Seconds: a plain "
                  "`solvers.solve` (no callback) for the iterations to target, median of 3.", "",
                  "| solver | iterations to within 0.1 dB | seconds | best dB in the run |", "|---|---|---|---|"]
        lines += [f"| {m} | {_fmt(s['iterations_to_target'])} | {_fmt(s['seconds_to_target'], 3)} | {s['best_db']:.2f} |"
                  for m, s in c["solvers"].items()]
        held = c.get("held_mib")
        if held:
            lines += ["", f"What a finished pg correction holds ({sum(held.values()):.0f} MiB of the "
                      f"{c['peak_gib'] * 1024:.0f} MiB peak; the rest is transient, the weights and steps "
                      "kept per operator, and the allocator's): "
                      + "; ".join(f"{k} {v:.1f} MiB" for k, v in held.items()) + "."]
        lines.append("")
    lines += ["## Scaling", "",
              "| panel | retina | pupils | rows | columns reached | nnz | P build s | M rays/s | set-up s "
              "| iteration ms | floor ms | P+P^T GiB | peak GiB |", "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results["scaling"]:
        head = f"| {r['panel']} | {r['retina']:g}x | {r['pupils']} |"
        if "nnz" not in r:
            lines.append(head + f" {r.get('skipped') or r.get('error')} |" + " |" * 9)
            continue
        lines.append(head + f" {r['rows']:,} | {r['columns_reached']:,} | {r['nnz']:,} | {r['build_s']:.2f} | "
                     f"{r['rays_per_s'] / 1e6:.0f} | {r['operator_setup_s']:.2f} | {r['iteration_ms']:.1f} | "
                     f"{r['floor_ms']:.1f} | {r['p_plus_pt_gib']:.2f} | {r['peak_gib']:.2f} |")
    lines += ["", f"![cost against nnz]({stem}.png)", ""]
    (out_dir / f"{stem}.md").write_text("\n".join(lines))
