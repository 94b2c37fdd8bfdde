"""``defectfix bench batch``: batch throughput per backend and the cost of one panel.

The same lot (simulated 10x ISO class IV maps on the prototype, one bundled view, SART) is run
by a process pool of 1 and 2 workers and by a Dask ``LocalCluster`` of 2 worker processes, each
from scratch into its own directory. The three runs are interleaved and repeated (``rounds``),
and each backend's fastest round is reported: the machine is shared, so compare the ratios
within one table rather than absolute numbers across runs. Writes ``batch.csv`` and ``batch.md``.

Columns: panels per minute over the whole call (pool or cluster start included) and over the
span from the first job's start to the last job's end; the cost per panel, averaged over the
jobs, split into P (the parent's cache load, the Dask scatter and each worker's one-time load and
operator set-up, spread over the panels; beside it the trace plus set-up that a per-task build
would repeat), the correction (resampling, SART, the rest: retinal images and metrics) and I/O
(map parsing, writing the PNG / NPY / metrics / retina figure and hashing them); and the CPU
seconds the worker spent per panel, which other load on the machine disturbs less than wall time.
"""

from __future__ import annotations

import csv
import os
import platform
import tempfile
import time
from pathlib import Path


__all__ = ["run_batch_benchmark"]

_COLUMNS = ("backend", "workers", "panels", "rounds", "wall_s", "panels_per_min", "span_panels_per_min",
            "speedup_vs_1", "p_reuse_ms_per_panel", "p_ms_if_per_task", "correct_ms", "resample_ms",
            "sart_ms", "other_correct_ms", "io_ms", "read_ms", "write_ms", "cpu_s_per_panel")


def _mean(values) -> float:
    values = list(values)
    return sum(values) / len(values) if values else 0.0


def _row(name, workers, summary, panels, per_task_s) -> dict:
    jobs = list(summary.job_timings.values())
    span = max(j["end_unix"] for j in jobs) - min(j["start_unix"] for j in jobs)
    p_total = summary.timings["projection_build_s"] + summary.timings["ship_s"] + sum(j["projection_s"] for j in jobs)
    correct = _mean(j["correct_s"] for j in jobs)
    resample, sart = _mean(j["resample_s"] for j in jobs), _mean(j["solve_s"] for j in jobs)
    read, write = _mean(j["read_s"] for j in jobs), _mean(j["write_s"] for j in jobs)
    wall = summary.timings["wall_s"]
    return {
        "backend": name, "workers": workers, "panels": panels, "wall_s": wall,
        "panels_per_min": 60 * panels / wall, "span_panels_per_min": 60 * panels / span,
        "p_reuse_ms_per_panel": 1000 * p_total / panels, "p_ms_if_per_task": 1000 * per_task_s,
        "correct_ms": 1000 * correct, "resample_ms": 1000 * resample, "sart_ms": 1000 * sart,
        "other_correct_ms": 1000 * (correct - resample - sart), "io_ms": 1000 * (read + write),
        "read_ms": 1000 * read, "write_ms": 1000 * write, "cpu_s_per_panel": _mean(j["cpu_s"] for j in jobs),
    }


def run_batch_benchmark(out_dir: Path, *, panels: int = 8, iterations: int = 30, geometry=None,
                        density_multiplier: float = 10.0, workers=(1, 2), dask_workers: int = 2,
                        rounds: int = 2, progress=None) -> list[dict]:
    """Run the lot on every backend, ``rounds`` times interleaved, and write ``batch.csv`` and
    ``batch.md`` under ``out_dir`` with each backend's fastest round."""
    from ..batch import BatchSettings, load_views, run_batch
    from ..defects import DefectMap
    from ..optics import DisplayGeometry
    from ..pipeline import solver_operator
    from ..pupils import projection_for

    geometry = geometry or DisplayGeometry.prototype()
    settings = BatchSettings(geometry=geometry, iterations=iterations)
    views = load_views(test_images="astronaut", geometry=geometry)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    load_before = os.getloadavg()
    best: dict[str, dict] = {}
    with tempfile.TemporaryDirectory(prefix="defectfix-bench-batch-") as tmp:
        tmp = Path(tmp)
        maps = tmp / "maps"
        maps.mkdir()
        for seed in range(panels):
            DefectMap.simulate(geometry.display_width_px, geometry.display_height_px,
                               density_multiplier=density_multiplier, seed=seed).write(maps / f"panel{seed:04d}.json")
        cache = tmp / "cache"
        projection_for(geometry, cache_dir=cache)  # traced once and stored, as a first batch does
        solver_operator(projection_for(geometry, cache=False))  # imports what the operator needs
        start = time.perf_counter()
        solver_operator(projection_for(geometry, cache=False))
        per_task_s = time.perf_counter() - start  # what every task would pay without sharing P
        runs = [(f"process pool ({n})", "local", {"workers": n}, n) for n in workers]
        runs.append((f"Dask LocalCluster ({dask_workers})", "dask", {"dask_local": dask_workers}, dask_workers))
        for round_ in range(rounds):
            for name, backend, options, count in runs:
                if progress:
                    progress(f"round {round_ + 1}/{rounds}: {name}")
                summary = run_batch(maps, views, tmp / f"{backend}-{count}-{round_}", settings, backend=backend,
                                    resume=False, cache_dir=cache, **options)
                if summary.counts["errors"]:
                    raise RuntimeError(f"{name}: {summary.counts['errors']} jobs failed")
                row = _row(name, count, summary, panels, per_task_s)
                if name not in best or row["panels_per_min"] > best[name]["panels_per_min"]:
                    best[name] = {**row, "rounds": rounds}
    rows = list(best.values())
    base = rows[0]["panels_per_min"]
    for row in rows:
        row["speedup_vs_1"] = row["panels_per_min"] / base
    _write(out_dir, rows, geometry=geometry, iterations=iterations, density_multiplier=density_multiplier,
           load=(load_before, os.getloadavg()))
    return rows


def _write(out_dir: Path, rows, *, geometry, iterations, density_multiplier, load) -> None:
    with open(out_dir / "batch.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=_COLUMNS, lineterminator="\n")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: f"{v:.3f}" if isinstance(v, float) else v for k, v in row.items()})
    panels, rounds = rows[0]["panels"], rows[0]["rounds"]
    lines = [
        "# Batch throughput",
        "",
        f"{panels} panels of {geometry.display_width_px} x {geometry.display_height_px} ({geometry.name}), "
        f"{density_multiplier:g}x ISO class IV defects, view 'astronaut', SART {iterations} iterations; "
        f"{os.cpu_count()} cores ({platform.processor() or platform.machine()}), shared with other work "
        f"(load average {load[0][0]:.1f} before, {load[1][0]:.1f} after). Each backend's fastest of "
        f"{rounds} interleaved rounds; compare the ratios within this table.",
        "Command: `defectfix bench batch` (or `python benchmarks/batch.py`).",
        "",
        "| backend | wall s | panels/min | panels/min (jobs' span) | speedup vs 1 | CPU s per panel |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(f"| {r['backend']} | {r['wall_s']:.1f} | {r['panels_per_min']:.1f} | "
                     f"{r['span_panels_per_min']:.1f} | {r['speedup_vs_1']:.2f} | {r['cpu_s_per_panel']:.2f} |")
    lines += [
        "",
        "Cost per panel (ms wall, mean over the jobs, measured inside the workers):",
        "",
        "| backend | P reuse (shared) | P if built per task | correct | of it: resample | SART | retina + metrics "
        "| I/O | of it: read map | write outputs |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['backend']} | {r['p_reuse_ms_per_panel']:.0f} | {r['p_ms_if_per_task']:.0f} | "
            f"{r['correct_ms']:.0f} | {r['resample_ms']:.0f} | {r['sart_ms']:.0f} | {r['other_correct_ms']:.0f} | "
            f"{r['io_ms']:.0f} | {r['read_ms']:.0f} | {r['write_ms']:.0f} |")
    lines += [
        "",
        "P reuse: the parent's P (loaded from the cache the first trace filled), the Dask scatter and "
        "each worker's one-time load and operator set-up (with the import of torch, which the operator "
        "uses), divided by the panels. P if built per task: the ray trace plus the operator set-up "
        "(transposes, SART weights) in a warm process, what each task would repeat without sharing P. "
        "I/O: parsing the map plus writing corrected.png (16-bit), corrected.npy, metrics.json and "
        "retina.png (a matplotlib figure, most of it) and hashing them for resume. CPU s per panel: "
        "CPU time of the worker process over a job (all its threads).",
        "",
    ]
    (out_dir / "batch.md").write_text("\n".join(lines))
