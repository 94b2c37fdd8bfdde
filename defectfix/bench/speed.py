"""``defectfix bench speed``: the SART kernel against scipy and the memory floor, the P builder,
the correction time and memory, and the scaling to the eye box and a 4K panel.

Everything runs in one call, so the ratios hold even though the machine is shared (absolute
times move with the load; every time is the median of several repeats, and the variants of one
table are timed interleaved, round by round, so that a burst of load hits them all alike).

Sections (all written to ``speed.md``; tables also to CSV, the plot to PNG):

- **kernel**: one RGB SART iteration on the same P by a straightforward ``scipy.sparse``
  transcription of eq. S.5 (full panel, ``P.T @``, NumPy vector work: the baseline a user would
  write), by ``solvers.SART`` on the fast operator, and by the fused kernel
  (:class:`solvers.kernels.SARTKernel`); the products alone in CSR (torch, scipy) and the
  padded gather layout; each against the memory-traffic floor.
- **floor**: bytes one iteration must move (P and P^T on the reached columns, each once: values,
  column indices, row pointers; and the vectors, each once: x in, x out, r, w o (P x - r), w, v)
  divided by the read bandwidth of a large array sum measured in the same run.
- **correction**: a prototype panel (bundled image, simulated 10x ISO class IV map, target 'panel'),
  P cached: seconds until the retinal PSNR is within 0.1 dB of the reference optimum, for each
  registered solver on the compacted problem; peak memory against P plus P^T.
- **scaling**: retina sampling x pupil positions x panel -> nnz, P build time, rays/s, iteration
  time, peak memory (each case in a fresh process, so its peak is its own).
"""

from __future__ import annotations

import csv
import json
import math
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
    """Median seconds of each callable, timed round by round (one call of each per round)."""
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


def floor_bytes(compact, channels: int = 3) -> dict:
    """Bytes one SART iteration must move on ``compact``, a P without unreached columns (see the
    module doc), e.g. ``operator.compacted()[0].matrix``."""
    M, n = compact.shape
    p = _csr_bytes(compact)
    pt = p - compact.indptr.nbytes + (n + 1) * compact.indptr.itemsize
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


def kernel_table(matrix, *, repeats: int, bandwidth: float, label: str, padded: bool = True) -> list[dict]:
    """Per-iteration times of every variant on ``matrix`` (interleaved) against the floor."""
    import scipy.sparse as sp

    import solvers
    from solvers.kernels import PaddedOperator, SARTKernel, compact_problem, fast_operator, torch_available

    matrix = sp.csr_array(matrix)
    M, N = matrix.shape
    rng = np.random.default_rng(0)
    panel = rng.random((N, 3), dtype=np.float32)
    mask = rng.random((N, 3)) < 0.003
    values = np.where(rng.random((N, 3)) < 0.5, 0.0, 1.0).astype(np.float32)
    target = (matrix @ panel).astype(np.float32)
    op = fast_operator(matrix)
    problem = solvers.Problem(op, target, mask, values)
    compact, compaction = compact_problem(problem)
    floor = floor_bytes(compact.operator.matrix)
    floor_s = floor["total"] / bandwidth

    w, v = scipy_sart_weights(matrix)
    state = {"m": np.where(mask, values, panel)}

    def baseline():
        state["m"] = scipy_sart_iteration(matrix, state["m"], target, w, v, mask, values)

    variants = {"scipy baseline (eq. S.5 on full P)": baseline}
    sart = solvers.SART(max_iter=1, tol=0.0, record_objective=False)
    sart_state = {}

    def sart_update():
        if not sart_state:
            sart_state["s"] = sart.init_state(compact, compaction.restrict(state["m"]))
            sart_state["x"] = sart_state["s"].x
        sart_state["x"], sart_state["s"] = sart.update(sart_state["x"], sart_state["s"], compact)

    variants["solvers.SART update, compacted, " + type(op).__name__] = sart_update
    cop = compact.operator
    xc = np.ascontiguousarray(compaction.restrict(panel))
    yc = np.ascontiguousarray(target)
    if torch_available():
        kernel = SARTKernel(compact)
        x = kernel.start(compaction.restrict(panel))
        variants["fused SARTKernel.step (torch CSR, compacted)"] = lambda: kernel.step(x)
        variants["gradient P^T(P m - r) (SARTKernel.gradient)"] = lambda: kernel.gradient(x)
        variants["products only: torch CSR P x + P^T y"] = lambda: (cop.matvec(xc), cop.rmatvec(yc))
        if padded:
            ell = PaddedOperator(compact.operator.matrix)
            variants["products only: padded gather layout (ELL, torch)"] = lambda: (ell.matvec(xc), ell.rmatvec(yc))
    scipy_compact = solvers.SparseOperator(cop.matrix)
    variants["products only: scipy CSR, compacted"] = lambda: (scipy_compact.matvec(xc), scipy_compact.rmatvec(yc))
    times = _interleaved(variants, repeats)
    base = times["scipy baseline (eq. S.5 on full P)"]
    return [{"problem": label, "variant": name, "nnz": int(matrix.nnz), "ms": 1e3 * t,
             "speedup_vs_baseline": base / t, "x_floor": t / floor_s, "floor_ms": 1e3 * floor_s}
            for name, t in times.items()]


# ------------------------------------------------------------------------------ worker processes


def _worker(task: dict) -> dict:
    """One measurement in a fresh process (its peak memory is its own); see the callers."""
    import solvers.kernels  # noqa: F401  (before torch: it sets torch's OpenMP wait policy)
    import torch  # noqa: F401  (imported before the baseline, so its own memory does not count)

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

    base = _rss_bytes()
    _reset_peak()
    start = time.perf_counter()
    eyebox = _eyebox(task["panel"], task["retina"], task["pupils"])
    build = time.perf_counter() - start
    P = eyebox.matrix
    sampling = eyebox.samplings[0]
    rays = P.shape[0] * sampling.pupil_samples
    start = time.perf_counter()
    op = eyebox.operator
    setup = time.perf_counter() - start
    N = P.shape[1]
    compact_op, compaction = op.compacted()
    panel = compaction.restrict(np.random.default_rng(0).random((N, 3), dtype=np.float32))
    kernel = SARTKernel(solvers.Problem(compact_op, compact_op.matvec(panel), None, None))
    x = kernel.start(panel * 0.5)
    iteration = _median_seconds(lambda: kernel.step(x), task["repeats"])
    floor = floor_bytes(kernel.problem.operator.matrix)
    return {"panel": task["panel"], "retina": task["retina"], "pupils": task["pupils"],
            "rows": int(P.shape[0]), "columns": int(N), "columns_reached": floor["n_used"],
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


def _correction_case(task: dict) -> dict:
    """Correct one panel with each solver, P cached; PSNR per iteration against the reference."""
    import solvers
    from solvers.kernels import compact_problem

    from ..metrics import psnr

    geometry = _geometry(task["panel"])
    panel, mask, values = _panel_problem(geometry)
    x0 = np.where(mask, values, panel)
    base = _rss_bytes()
    _reset_peak()
    start = time.perf_counter()
    eyebox = _eyebox(task["panel"], task["retina"], task["pupils"], cache=True, cache_dir=task["cache_dir"])
    load = time.perf_counter() - start
    start = time.perf_counter()
    op = eyebox.operator
    target = op.matvec(panel)
    compact_op, compaction = op.compacted() if hasattr(op, "compacted") else (op, None)
    if compaction is None:
        compact, compaction = compact_problem(solvers.Problem(op, target, mask, values))
    else:
        compact = solvers.Problem(compact_op, target, compaction.restrict(mask), compaction.restrict(values))
    setup = time.perf_counter() - start
    xs = compaction.restrict(x0)
    methods = [m for m in task["methods"] if m in solvers.available()]
    # The peak of a correction as a user runs it (no measuring callback); also the warm-up that
    # caches the solver's per-operator data (weights, Lipschitz constant).
    solvers.solve(compact, method=methods[0], x0=xs, max_iter=20, tol=0.0)
    peak = _rss_bytes("VmHWM") - base
    lit = _lit_rows(eyebox)
    scale = np.repeat(np.sqrt(eyebox.weights), eyebox.rows_per_pupil)[:, None]
    truth = (target / np.where(scale > 0, scale, 1))[lit]
    cop = compact.operator

    def quality(x):
        return psnr(truth, (cop.matvec(np.ascontiguousarray(x, dtype=np.float32)) / np.where(scale > 0, scale, 1))[lit])

    runs = {}
    for method in methods:
        options = {"record_objective": False} if method in ("pg", "sart") else {}
        iterations = task["iterations"]
        solvers.solve(compact, method=method, x0=xs, max_iter=1, tol=0.0, **options)  # caches weights / L
        curve, spent = [], [0.0]

        def record(info, curve=curve, spent=spent):
            t0 = time.perf_counter()
            curve.append((info["iteration"], info["elapsed_s"] - spent[0], quality(info["x"])))
            spent[0] += time.perf_counter() - t0

        start = time.perf_counter()
        result = solvers.solve(compact, method=method, x0=xs, max_iter=iterations, tol=0.0,
                               callback=record, **options)
        runs[method] = {"curve": curve, "wall_s": time.perf_counter() - start - spent[0],
                        "iterations": int(result.iterations)}
    reference_method = next(m for m in ("reference", "pg", "sart") if m in solvers.available())
    reference = solvers.solve(compact, method=reference_method, x0=xs, max_iter=task["reference_iterations"])
    reference_db = max(quality(reference.x), max(c[2] for run in runs.values() for c in run["curve"]))
    out = {"panel": task["panel"], "retina": task["retina"], "pupils": task["pupils"], "nnz": int(eyebox.matrix.nnz),
           "load_s": load, "setup_s": setup, "defective_db": quality(xs), "reference_db": reference_db,
           "reference": f"{reference_method}, {task['reference_iterations']} iterations",
           "peak_gib": peak / _GIB, "p_plus_pt_gib": (2 * _csr_bytes(eyebox.matrix)) / _GIB, "solvers": {}}
    for method, run in runs.items():
        hit = next((c for c in run["curve"] if c[2] >= reference_db - _PSNR_MARGIN_DB), None)
        best = max(c[2] for c in run["curve"])
        out["solvers"][method] = {
            "iterations_to_target": hit[0] if hit else None, "seconds_to_target": hit[1] if hit else None,
            "best_db": best, "iterations_run": run["iterations"], "wall_s": run["wall_s"],
            "ms_per_iteration": 1e3 * run["wall_s"] / max(1, run["iterations"]),
        }
    return out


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
    for retina, pupils in (((4.0, 1), (2.0, 9)) if quick else ((4.0, 1), (4.0, 25))):
        say(f"kernel table: prototype, {retina:g}x retina, {pupils} pupil(s)")
        P = _eyebox("prototype", retina, pupils).matrix
        kernel_rows += kernel_table(P, repeats=repeats, bandwidth=bw, padded=not quick,
                                    label=f"prototype, {retina:g}x retina, {pupils} pupil(s)")
        del P

    corrections = []
    # (retina, pupils, iterations per solver, iterations of the reference optimum)
    cases = [(2.0, 1, 60, 300)] if quick else [(2.0, 1, 300, 1500), (4.0, 1, 300, 1500), (4.0, 25, 200, 500)]
    with tempfile.TemporaryDirectory(prefix="defectfix-speed-") as cache_dir:
        for retina, pupils, iterations, reference_iterations in cases:
            say(f"correction: prototype, {retina:g}x retina, {pupils} pupil(s)")
            _eyebox("prototype", retina, pupils, cache=True, cache_dir=cache_dir)  # P cached
            task = {"kind": "correction", "panel": "prototype", "retina": retina, "pupils": pupils,
                    "cache_dir": cache_dir, "iterations": iterations, "methods": ["pg", "sart"],
                    "reference_iterations": reference_iterations}
            corrections.append({"task": task, **_run_worker(task, timeout=3000)})

    scaling = []
    grid = [("prototype", 2.0, 1), ("prototype", 2.0, 9)] if quick else \
        [(panel, r, k) for panel in ("prototype", "4k") for r in (2.0, 4.0) for k in (1, 9, 25)]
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
    """(target, measured, met) rows of the issue's targets."""
    rows = []
    kernel = {(r["problem"], r["variant"]): r for r in results["kernel"]}
    problems = list(dict.fromkeys(r["problem"] for r in results["kernel"]))
    fused = "fused SARTKernel.step (torch CSR, compacted)"
    single, stacked = problems[0], problems[-1]
    if (single, fused) in kernel:
        r = kernel[(single, fused)]
        rows.append((f"RGB SART iteration, {single}: >= 5x faster than the scipy baseline",
                     f"{r['speedup_vs_baseline']:.1f}x ({r['ms']:.1f} ms vs "
                     f"{r['ms'] * r['speedup_vs_baseline']:.1f} ms)", r["speedup_vs_baseline"] >= 5))
        s = kernel[(stacked, fused)]
        rows.append((f"RGB SART iteration, {stacked}: within 2x of the memory floor",
                     f"{s['x_floor']:.2f}x floor ({s['ms']:.1f} ms vs floor {s['floor_ms']:.1f} ms)",
                     s["x_floor"] <= 2))
    centred = results["builder"][0]
    rows.append(("P builder: >= 20 M rays/s", f"{centred['rays_per_s'] / 1e6:.0f} M rays/s ({centred['case']})",
                 centred["rays_per_s"] >= 20e6))
    limits = {1: 1.0, 25: 20.0}
    for c in results["corrections"]:
        if "error" in c:
            rows.append((f"correction, {c['task']['pupils']} pupil(s)", c["error"], False))
            continue
        limit = limits.get(c["pupils"], 20.0)
        best = min(((m, s) for m, s in c["solvers"].items() if s["seconds_to_target"] is not None),
                   key=lambda ms: ms[1]["seconds_to_target"], default=None)
        label = (f"correct one prototype panel, 10x class IV, {c['pupils']} pupil(s), {c['retina']:g}x retina, "
                 f"to within 0.1 dB of the reference optimum ({c['reference_db']:.2f} dB): < {limit:g} s, P cached")
        if best:
            m, s = best
            rows.append((label, f"{s['seconds_to_target']:.2f} s ({m}, {s['iterations_to_target']} iterations)",
                         s["seconds_to_target"] < limit))
        else:
            got = ", ".join(f"{m}: {s['best_db']:.2f} dB after {s['iterations_run']} it. ({s['wall_s']:.1f} s)"
                            for m, s in c["solvers"].items())
            rows.append((label, f"not reached; {got}", False))
        rows.append((f"peak memory of that correction <= 2x bytes of P + P^T ({c['p_plus_pt_gib']:.2f} GiB)",
                     f"{c['peak_gib']:.2f} GiB = {c['peak_gib'] / c['p_plus_pt_gib']:.2f}x",
                     c["peak_gib"] <= 2 * c["p_plus_pt_gib"]))
    return rows


_SCALING_COLUMNS = ("panel", "retina", "pupils", "rows", "columns_reached", "nnz", "build_s", "rays_per_s",
                    "operator_setup_s", "iteration_ms", "floor_ms", "p_plus_pt_gib", "peak_gib", "skipped", "error")
_KERNEL_COLUMNS = ("problem", "variant", "nnz", "ms", "speedup_vs_baseline", "x_floor", "floor_ms")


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
        "# Speed: SART kernel, memory floor, P builder, eye-box scaling",
        "",
        f"`defectfix bench speed{' --quick' if results['quick'] else ''}` on {results['machine']}; "
        f"{results['seconds']:.0f} s in all. The machine is shared: every time is the median of "
        f"{results['repeats']} repeats, the variants of one table timed interleaved; compare ratios within this run.",
        "",
        f"Read bandwidth (sum of a {bw['array_bytes'] / _GIB:.2f} GiB float32 array): "
        f"NumPy {bw['numpy'] / 1e9:.1f} GB/s" + (f", torch ({bw.get('torch_threads')} threads) "
                                                  f"{bw['torch'] / 1e9:.1f} GB/s" if "torch" in bw else "")
        + f"; the floor uses {bw['best'] / 1e9:.1f} GB/s.",
        "",
        "## Targets",
        "",
        "| target | measured | met |",
        "|---|---|---|",
    ]
    lines += [f"| {t} | {m} | {'yes' if ok else '**no**'} |" for t, m, ok in _targets(results)]
    lines += ["", "## One RGB SART iteration", "",
              "Floor: bytes of P and P^T on the reached columns (values, indices, row pointers) and of x in, "
              "x out, r, w o (P x - r), w, v, each once, over the read bandwidth above.", "",
              "| problem | variant | nnz | ms | vs baseline | x floor |", "|---|---|---|---|---|---|"]
    lines += [f"| {r['problem']} | {r['variant']} | {r['nnz']:,} | {r['ms']:.2f} | {r['speedup_vs_baseline']:.1f}x "
              f"| {r['x_floor']:.2f} |" for r in results["kernel"]]
    lines += ["", "## P builder", "", "| case | rays | nnz | s | M rays/s |", "|---|---|---|---|---|"]
    lines += [f"| {r['case']} | {r['rays']:,} | {r['nnz']:,} | {r['seconds']:.3f} | {r['rays_per_s'] / 1e6:.0f} |"
              for r in results["builder"]]
    lines += ["", "## Correction of one panel (P cached)", ""]
    for c in results["corrections"]:
        if "error" in c:
            lines.append(f"- {c['task']['pupils']} pupil(s): {c['error']}")
            continue
        lines += [f"{c['pupils']} pupil(s), {c['retina']:g}x retina, {c['nnz']:,} nonzeros: P load {c['load_s']:.2f} s, "
                  f"operator set-up once per P {c['setup_s']:.2f} s; uncorrected {c['defective_db']:.2f} dB, "
                  f"reference optimum {c['reference_db']:.2f} dB ({c['reference']}); peak memory "
                  f"{c['peak_gib']:.2f} GiB for P + P^T of {c['p_plus_pt_gib']:.2f} GiB.", "",
                  "| solver | iterations to within 0.1 dB | seconds | best dB | ms / iteration |", "|---|---|---|---|---|"]
        lines += [f"| {m} | {_fmt(s['iterations_to_target'])} | {_fmt(s['seconds_to_target'])} | {s['best_db']:.2f} "
                  f"| {s['ms_per_iteration']:.1f} |" for m, s in c["solvers"].items()]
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
