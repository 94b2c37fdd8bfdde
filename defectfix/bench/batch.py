"""``defectfix bench batch``: batch throughput per backend and where a panel's time goes.

The same lot (simulated 10x ISO class IV maps on the prototype, one bundled view, SART; one or
several lot sizes, the first N of the same maps) is run by a process pool of 1 and 2 workers and by a Dask ``LocalCluster`` of 2 worker processes, each
from scratch into its own directory. The runs are interleaved and repeated (``rounds``), and
each backend's median over the rounds is reported (the machine is shared: compare the ratios
within one table rather than absolute numbers across runs; the load average at the start of
every run is recorded). Then one panel is corrected in this process, stage by stage, a few
times. Writes ``batch.csv`` and ``batch.md``; with ``baseline`` (an earlier ``batch.csv``, e.g.
the version before a change) its rows are shown beside the new ones.

Throughput: panels per minute over the whole call, timed around ``run_batch`` (pool or cluster
start, P load, the report files and figures included) and over the span from the first job's start to the last job's end (the steady state
a long lot runs at). Stages per panel (ms wall, mean over the jobs, measured in the workers):
read (parse the map), resample (the view into m0: once per view in the parent, which shares it
with the workers; what they measure is loading it, spread over their jobs), solve (SART; of it the iterations and the per-solve set-up), retina + metrics
(retinal images, PSNR / SSIM, the magnifier baseline) and outputs (corrected.png 16-bit, .npy,
metrics.json, hashing them (BLAKE2b) for resume; retina.png only with ``figures``). P: the parent's load
of the cached P, the Dask scatter and each worker's one-time load and operator set-up, spread
over the panels.
"""

from __future__ import annotations

import csv
import os
import platform
import shutil
import statistics
import tempfile
import time
from pathlib import Path

__all__ = ["run_batch_benchmark", "profile_panel"]

_COLUMNS = ("variant", "backend", "workers", "panels", "rounds", "load_1min", "wall_s", "panels_per_min",
            "span_panels_per_min", "speedup_vs_1", "p_reuse_ms_per_panel", "p_ms_if_per_task", "read_ms",
            "resample_ms", "solve_ms", "iterations_ms", "solver_setup_ms", "metrics_ms", "outputs_ms",
            "panel_ms", "figure_ms", "cpu_s_per_panel", "cpu_bound_panels_per_min", "outside_span_s",
            "report_figures_s")

#: The ``backend`` of the one-panel, in-process stage profile's row.
PROFILE_ROW = "one panel, in process"

#: How an older ``batch.csv`` (before the per-stage columns) maps onto the stages.
_OLD_COLUMNS = {"sart_ms": "solve_ms", "other_correct_ms": "metrics_ms", "write_ms": "outputs_ms"}

_STAGES = ("resample", "solve", "iterations", "solver_setup", "metrics", "outputs", "figure")


def _mean(values) -> float:
    values = list(values)
    return sum(values) / len(values) if values else 0.0


def _row(name, workers, summary, panels, per_task_s, load, call_s) -> dict:
    jobs = list(summary.job_timings.values())
    span = max(j["end_unix"] for j in jobs) - min(j["start_unix"] for j in jobs)
    p_total = summary.timings["projection_build_s"] + summary.timings["ship_s"] + sum(j["projection_s"] for j in jobs)
    correct, solve = _mean(j["correct_s"] for j in jobs), _mean(j["solve_s"] for j in jobs)
    # (versions before the split timed the solve as a whole: no iterations, no set-up)
    iterations = _mean(j["iterations_s"] for j in jobs) if all("iterations_s" in j for j in jobs) else None
    stages = {"read_ms": _mean(j["read_s"] for j in jobs), "resample_ms": _mean(j["resample_s"] for j in jobs),
              "solve_ms": solve, "metrics_ms": correct - solve, "outputs_ms": _mean(j["write_s"] for j in jobs)}
    stages = {k: 1000 * v for k, v in stages.items()}
    wall = call_s  # the whole call as its caller sees it, the report files included
    row = {
        "variant": "after", "backend": name, "workers": workers, "panels": panels, "load_1min": load,
        "wall_s": wall, "panels_per_min": 60 * panels / wall, "span_panels_per_min": 60 * panels / span,
        "p_reuse_ms_per_panel": 1000 * p_total / panels, "p_ms_if_per_task": 1000 * per_task_s, **stages,
        "iterations_ms": None if iterations is None else 1000 * iterations,
        "solver_setup_ms": None if iterations is None else 1000 * (solve - iterations),
        "panel_ms": sum(stages.values()), "cpu_s_per_panel": _mean(j["cpu_s"] for j in jobs),
    }
    # what the workers would reach with a core each and nothing else running: the shared
    # machine's load moves wall times much more than CPU times
    row["cpu_bound_panels_per_min"] = workers * 60 / row["cpu_s_per_panel"] if row["cpu_s_per_panel"] else None
    # the fixed costs of the call: all but the jobs' span (start, P, report), and of it the
    # report's worst-panel figures
    row["outside_span_s"] = wall - span
    row["report_figures_s"] = summary.timings.get("report_figures_s")
    return row


def _median_row(rows: list[dict]) -> dict:
    """Each numeric column's median over the rounds (the text columns of the first)."""
    out = dict(rows[0])
    for key, value in rows[0].items():
        if isinstance(value, float):
            out[key] = statistics.median(r[key] for r in rows)
    return out


def profile_panel(geometry, projection, view, maps, *, spec=None, out_dir: Path) -> dict:
    """One panel's stages in this process, in ms, median over ``maps`` (after one warm-up).

    Stages: 'resample' (:func:`~defectfix.resample.resample_view`, its per-geometry lookup
    cached), 'solve' (of it 'iterations' and 'solver_setup'), 'metrics' (the rest of
    :func:`~defectfix.pipeline.correct_panel`), 'outputs' (:func:`~defectfix.report.write_correction`
    without the figure) and 'figure' (retina.png alone, as a batch draws it), plus 'panel' (all but the figure).
    """
    from ..batch.backends import FIGURE_DPI
    from ..pipeline import correct_panel
    from ..report import save_retina_figure, write_correction
    from ..resample import resample_view

    samples = []
    for i, defects in enumerate([maps[0], *maps]):
        start = time.perf_counter()
        panel = resample_view(view, geometry)
        resample = time.perf_counter() - start
        start = time.perf_counter()
        result = correct_panel(view, defects, geometry, spec, projection=projection, panel=panel)
        correct = time.perf_counter() - start
        start = time.perf_counter()
        write_correction(result, out_dir / f"p{i}", figure=False)
        outputs = time.perf_counter() - start
        start = time.perf_counter()
        save_retina_figure(result, out_dir / f"p{i}" / "retina.png", title="profile", dpi=FIGURE_DPI)
        figure = time.perf_counter() - start
        solve, its = result.timings_s["solve"], result.timings_s["iterations"]
        if i:  # the first is a warm-up (imports, caches)
            samples.append({"resample": resample, "solve": solve, "iterations": its, "solver_setup": solve - its,
                            "metrics": correct - solve, "outputs": outputs, "figure": figure})
    stages = {k: 1000 * statistics.median(s[k] for s in samples) for k in _STAGES}
    stages["panel"] = sum(stages[k] for k in ("resample", "solve", "metrics", "outputs"))
    return stages


def _read_baseline(path) -> list[dict]:
    """Rows of an earlier ``batch.csv`` (its 'after' rows) as 'before' rows in this module's columns."""
    rows = []
    with open(path, newline="") as handle:
        for raw in csv.DictReader(handle):
            row = {}
            for key, value in raw.items():
                key = _OLD_COLUMNS.get(key, key)
                try:
                    row[key] = float(value)
                except (TypeError, ValueError):
                    row[key] = value
            if raw.get("variant", "after") != "after":
                continue
            row["variant"] = "before"
            if not isinstance(row.get("panel_ms"), float):
                row["panel_ms"] = sum(v for k in ("read_ms", "resample_ms", "solve_ms", "metrics_ms", "outputs_ms")
                                      if isinstance(v := row.get(k), float))
            rows.append(row)
    return rows


def run_batch_benchmark(out_dir: Path, *, panels=8, spec=None, geometry=None,
                        density_multiplier: float = 10.0, workers=(1, 2), dask_workers: int = 2,
                        rounds: int = 2, baseline=None, notes=(), progress=None) -> list[dict]:
    """Run the lot on every backend, ``rounds`` times interleaved, profile one panel, and write
    ``batch.csv`` and ``batch.md`` under ``out_dir`` (each backend's median over the rounds).

    Parameters
    ----------
    panels : int or sequence of int
        Lot sizes: each is run on every backend (the lots are the first N of the same maps),
        one size after the other.
    baseline : path, optional
        An earlier ``batch.csv`` whose rows are shown as 'before' beside this run's.
    spec : CorrectionSpec, optional
        What each panel's correction does (default: ``CorrectionSpec()``, every default).
    notes : sequence of str
        Lines for ``batch.md`` (what 'before' and 'after' are, say).
    """
    from ..batch import BatchSettings, load_views, run_batch
    from ..defects import DefectMap
    from ..optics import DisplayGeometry
    from ..pipeline import solver_operator
    from ..pupils import projection_for

    geometry = geometry or DisplayGeometry.prototype()
    from ..spec import CorrectionSpec

    spec = spec if spec is not None else CorrectionSpec()
    settings = BatchSettings(geometry=geometry, spec=spec)
    views = load_views(test_images="astronaut", geometry=geometry)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    before = _read_baseline(baseline) if baseline else []
    sizes = [int(panels)] if isinstance(panels, (int, float)) else [int(n) for n in panels]
    per_backend: dict[tuple, list] = {}
    with tempfile.TemporaryDirectory(prefix="defectfix-bench-batch-") as tmp:
        tmp = Path(tmp)
        defect_maps = []
        for seed in range(max(sizes)):
            defect_maps.append(DefectMap.simulate(geometry.display_width_px, geometry.display_height_px,
                                                  density_multiplier=density_multiplier, seed=seed))
        for size in sizes:
            (tmp / f"maps{size}").mkdir()
            for seed, defects in enumerate(defect_maps[:size]):
                defects.write(tmp / f"maps{size}" / f"panel{seed:04d}.json")
        cache = tmp / "cache"
        projection_for(geometry, cache_dir=cache)  # traced once and stored, as a first batch does
        solver_operator(projection_for(geometry, cache=False))  # imports what the operator needs
        start = time.perf_counter()
        solver_operator(projection_for(geometry, cache=False))
        per_task_s = time.perf_counter() - start  # what every task would pay without sharing P
        runs = [(f"process pool ({n})", "local", {"workers": n}, n) for n in workers]
        runs.append((f"Dask LocalCluster ({dask_workers})", "dask", {"dask_local": dask_workers}, dask_workers))
        for size in sizes:
            for round_ in range(rounds):
                for name, backend, options, count in runs:
                    if progress:
                        progress(f"{size} panels, round {round_ + 1}/{rounds}: {name}")
                    load = os.getloadavg()[0]
                    out = tmp / f"{backend}-{count}-{size}-{round_}"
                    start = time.perf_counter()
                    summary = run_batch(tmp / f"maps{size}", views, out, settings, backend=backend,
                                        resume=False, cache_dir=cache, **options)
                    call_s = time.perf_counter() - start
                    if summary.counts["errors"]:
                        raise RuntimeError(f"{name}: {summary.counts['errors']} jobs failed")
                    per_backend.setdefault((size, name), []).append(
                        _row(name, count, summary, size, per_task_s, load, call_s))
                    shutil.rmtree(out)  # a 96-panel lot writes 1.6 GB
        if progress:
            progress("one panel in this process, stage by stage")
        projection = projection_for(geometry, cache_dir=cache)
        profile = profile_panel(geometry, projection, next(iter(views.values())), defect_maps[:5],
                                spec=spec, out_dir=tmp / "profile")
    rows = [{**_median_row(r), "rounds": rounds} for r in per_backend.values()]
    for row in rows:  # against the first backend (a pool of 1) on the same lot
        base = next(r for r in rows if r["panels"] == row["panels"])["panels_per_min"]
        row["speedup_vs_1"] = row["panels_per_min"] / base
    loads = [r["load_1min"] for runs_ in per_backend.values() for r in runs_]
    rows.append({"variant": "after", "backend": PROFILE_ROW, "workers": 1, "panels": 5, "rounds": 1,
                 "load_1min": os.getloadavg()[0], **{f"{k}_ms": v for k, v in profile.items()}})
    _write(out_dir, before + rows, geometry=geometry, spec=spec,
           density_multiplier=density_multiplier, loads=loads, notes=notes)
    return rows


def _fmt(value, digits=0) -> str:
    return f"{value:.{digits}f}" if isinstance(value, float) else ("-" if value in (None, "") else str(value))


def _write(out_dir: Path, rows, *, geometry, spec, density_multiplier, loads, notes=()) -> None:
    with open(out_dir / "batch.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=_COLUMNS, lineterminator="\n", extrasaction="ignore")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: f"{v:.3f}" if isinstance(v, float) else v for k, v in row.items()})
    new = [r for r in rows if r["variant"] == "after" and r["backend"] != PROFILE_ROW]
    sizes, rounds = sorted({int(r["panels"]) for r in new}), new[0]["rounds"]
    profiles = [r for r in rows if r["backend"] == PROFILE_ROW]
    rows = [r for r in rows if r["backend"] != PROFILE_ROW]
    lines = [
        "# Batch throughput",
        "",
        f"Lots of {' and '.join(map(str, sizes))} panels of {geometry.display_width_px} x {geometry.display_height_px} ({geometry.name}), "
        f"{density_multiplier:g}x ISO class IV defects, view 'astronaut', {spec.solver}: {spec.stop.describe()}; "
        f"{os.cpu_count()} cores ({platform.processor() or platform.machine()}), shared with other work "
        f"(1-minute load average {min(loads):.1f} to {max(loads):.1f} at the runs' starts, median "
        f"{statistics.median(loads):.1f}). Each backend's median of {rounds} interleaved rounds; compare the "
        "ratios within this table.",
        "Command: `defectfix bench batch` (or `python benchmarks/batch.py`).",
        *(f"{note}" for note in notes),
        "",
        "| variant | panels | backend | load | wall s | panels/min | panels/min (jobs' span) | CPU s per panel "
        "| panels/min if CPU-bound | outside the span s | of it: report figures s |",
        "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        cpu_bound = r.get("cpu_bound_panels_per_min")
        if not isinstance(cpu_bound, float) and isinstance(r.get("cpu_s_per_panel"), float):
            cpu_bound = float(r["workers"]) * 60 / r["cpu_s_per_panel"]
        lines.append(f"| {r['variant']} | {_fmt(int(r['panels']))} | {r['backend']} | {_fmt(r.get('load_1min'), 1)} | "
                     f"{_fmt(r['wall_s'], 1)} | "
                     f"{_fmt(r['panels_per_min'], 1)} | {_fmt(r['span_panels_per_min'], 1)} | "
                     f"{_fmt(r['cpu_s_per_panel'], 2)} | {_fmt(cpu_bound, 0)} | {_fmt(r.get('outside_span_s'), 1)} | "
                     f"{_fmt(r.get('report_figures_s'), 1)} |")
    lines += [
        "",
        "Cost per panel by stage (ms wall, mean over the jobs, measured inside the workers):",
        "",
        "| variant | panels | backend | P (shared) | read map | resample | solve | of it: iterations | solver set-up "
        "| retina + metrics | outputs | panel |",
        "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['variant']} | {_fmt(int(r['panels']))} | {r['backend']} | {_fmt(r.get('p_reuse_ms_per_panel'))} | "
            f"{_fmt(r.get('read_ms'))} | "
            f"{_fmt(r.get('resample_ms'))} | {_fmt(r.get('solve_ms'))} | {_fmt(r.get('iterations_ms'))} | "
            f"{_fmt(r.get('solver_setup_ms'))} | {_fmt(r.get('metrics_ms'))} | {_fmt(r.get('outputs_ms'))} | "
            f"{_fmt(r.get('panel_ms'))} |")
    lines += [
        "",
        "One panel in the benchmark's process (ms, median of 5 panels after a warm-up; the figure is drawn "
        "apart, as a batch with `--figures` would):",
        "",
        "| variant | load | resample | solve | of it: iterations | solver set-up | retina + metrics | outputs "
        "| panel | retina.png |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        *("| " + " | ".join([r["variant"], _fmt(r.get("load_1min"), 1)] + [
            _fmt(r.get(f"{k}_ms")) for k in ("resample", "solve", "iterations", "solver_setup", "metrics",
                                              "outputs", "panel", "figure")]) + " |" for r in profiles),
        "",
        "Panels/min: over the whole call, timed around `run_batch` (pool or cluster start, P load, the "
        "report files and figures included; 'before' rows, from an earlier batch.csv, took the call's "
        "own `wall_s`, which stops before the report files: about 0.4 s less); over the jobs' span (first job's start to last job's end, the steady state of a long "
        "lot); if CPU-bound: workers x 60 / CPU s per panel, what the workers would reach with a core each "
        "on an otherwise idle machine (an estimate: the load of other work moves wall times far more than "
        "CPU times). Outside the span: the whole call's wall time less the jobs' span (pool or cluster start "
        "and each worker's imports, P, the report); of it the report figures: what is left of drawing "
        "retina.png of the report's 6 worst panels after the last job (drawn by this process from the "
        "retinal images the jobs send back, each as soon as it is certain to be among the worst, so mostly "
        "during the lot's tail; 'before': by the workers after the jobs, recomputed).",
        "",
        "P (shared): the parent's P (loaded from the cache the first trace filled), the Dask scatter and "
        "each worker's one-time load and operator set-up, divided by the panels. Resample: once per view in the "
        "parent while the pool or the cluster starts (the workers load that m0, and the magnifier baseline, "
        "from a file under the output; 'before': once per view and worker process), as the workers measure "
        "it, spread over their jobs. Solve: the whole `solvers.solve` call; iterations: its "
        "iterations without the per-solve set-up (problem checks, compaction, the final objective and KKT "
        "residual). Retina + metrics: the rest of `correct_panel` (retinal images, PSNR / SSIM over the lit "
        "region, the magnifier baseline; what does not depend on the defects is kept per view and P). Outputs: "
        "corrected.png (16-bit), corrected.npy, metrics.json and hashing them (BLAKE2b) for resume; a batch "
        "draws retina.png only with `--figures` (and for the report's worst panels, after the jobs), at "
        "the retinal images' own resolution. 'before' rows (if any) come from an earlier batch.csv, measured "
        "in its own run: their stage split is the same jobs' timings under the older column names (solve = "
        "SART, retina + metrics = the rest of the correction, outputs = writing, retina.png included).",
        "",
    ]
    (out_dir / "batch.md").write_text("\n".join(lines))
